"""The numpy MiniLM (the cold query's text encoder) against the transformers path it replaces."""

import numpy as np

from backends.minilm_numpy import load_numpy_minilm
from backends.text import MiniLMTextEncoder


def test_numpy_minilm_matches_transformers():
    texts = ["sofa", "a soft couch", "the wooden table by the window, with a lamp on it", "Öl & ßtraße!"]
    got = load_numpy_minilm().encode(texts)
    ref = MiniLMTextEncoder().encode(texts)
    assert got.shape == ref.shape == (4, 384)
    assert np.abs(got - ref).max() < 1e-5
    assert np.allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-6)
    assert load_numpy_minilm().encode([]).shape == (0, 384)

"""The real bundled text encoder, once: free text lands near its synonym after g as before it."""

import numpy as np
import pytest
import torch

from semantic.autoencoder import train_autoencoder
from semantic.query import FieldSpace
from semantic.text import encode_texts, load_text_encoder


@pytest.fixture(scope="module")
def vocab():
    try:
        load_text_encoder("minilm")
    except Exception as e:  # pragma: no cover - the package is a dependency
        pytest.skip(f"bundled MiniLM not loadable: {e}")
    names = ["sofa", "lamp", "floor", "wall", "table"]
    return names, encode_texts(names)


def test_synonyms_are_nearest_in_text_space(vocab):
    names, T = vocab
    q = encode_texts(["couch", "a soft couch", "light"])
    assert q.shape == (3, 384) and np.allclose(np.linalg.norm(q, axis=1), 1, atol=1e-5)
    assert [names[i] for i in (q @ T.T).argmax(1)] == ["sofa", "sofa", "lamp"]


def test_synonym_survives_the_autoencoder(vocab):
    """Trained on noisy copies of the vocabulary only, g still maps 'couch' closest to g('sofa')."""
    names, T = vocab
    rng = np.random.default_rng(0)
    y = np.repeat(np.arange(len(names)), 40)
    f = T[y] + 0.5 * rng.normal(size=(len(y), T.shape[1])).astype(np.float32) / np.sqrt(T.shape[1])
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    torch.set_num_threads(1)
    model, _ = train_autoencoder(f, y, T, latent_dim=6, epochs=30, batch_size=64, lr=2e-3)
    space = FieldSpace(model)
    tz = torch.nn.functional.normalize(space.embed_features(T), dim=-1)
    qz = torch.nn.functional.normalize(space.embed_texts(["couch"]), dim=-1)
    assert names[int((qz @ tz.T).argmax())] == "sofa"

"""Free text -> the VLM text space (D), through the encoder that embedded the vocabulary T
(`backends/text.py`), loaded once per process."""

from __future__ import annotations

import functools
from typing import Sequence

import numpy as np

from backends.text import TextEncoder, make_text_encoder

CANONICAL_NEGATIVES = ("object", "things", "stuff", "texture")


@functools.lru_cache(maxsize=4)
def load_text_encoder(name: str = "minilm", checkpoint: str = "") -> TextEncoder:
    """The text encoder a config names (`features.text_encoder`, `features.checkpoint`), cached."""
    return make_text_encoder(name, checkpoint, key="render.text_encoder")


def encode_texts(texts: Sequence[str], name: str = "minilm", checkpoint: str = "") -> np.ndarray:
    """[n, D] f32 L2-normalised embeddings of `texts`."""
    emb = np.asarray(load_text_encoder(name, checkpoint).encode(list(texts)), np.float32)
    return emb / np.maximum(np.linalg.norm(emb, axis=-1, keepdims=True), 1e-12)

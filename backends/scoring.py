"""Scoring features against the vocabulary: the VLM's label and confidence of a feature.

confidence = max over classes of softmax(cos(F, T) / temperature). With unit features and text
embeddings, cos is a dot product. The temperature sets how sharp the softmax is and so what
tau1 = 0.45 and tau2 = 0.6 mean; see stages/features.py (Params.temperature) for the choice.
"""

from __future__ import annotations

import numpy as np


def classify(features: np.ndarray, text: np.ndarray, temperature: float) -> tuple[np.ndarray, np.ndarray]:
    """(argmax labels int16, max-softmax confidence float32), both of shape features.shape[:-1].

    features: [..., D] (unit rows; float16 or float32); text: [K, D] unit rows.
    """
    import torch

    shape = features.shape[:-1]
    f = torch.from_numpy(np.ascontiguousarray(features, dtype=np.float32).reshape(-1, features.shape[-1]))
    t = torch.from_numpy(np.ascontiguousarray(text, dtype=np.float32))
    if f.shape[0] == 0:
        return np.zeros(shape, np.int16), np.zeros(shape, np.float32)
    prob = torch.softmax((f @ t.T) / float(temperature), dim=-1)
    conf, lab = prob.max(dim=-1)
    return lab.numpy().astype(np.int16).reshape(shape), conf.numpy().astype(np.float32).reshape(shape)


def unit_rows(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)

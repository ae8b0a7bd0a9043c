"""A query without torch: the numpy twins of the per-query steps, for a one-shot `econsg query` whose
start-up is mostly imports (torch alone is ~1.5 s of a 6 s cold query on this machine).

g (the autoencoder's encoder) from its weight arrays, LERF relevancy, the contrast set, the
selection of Gaussians, their largest cluster and bounding box. `semantic.query` keeps the torch
versions every other caller uses; `largest_cluster` and `bounding_box` are shared (the torch side
calls these), and tests/semantic/test_light.py holds the rest equal to their torch twins.
"""

from __future__ import annotations

import numpy as np

from semantic.text import CANONICAL_NEGATIVES  # noqa: F401 - the phrases whose latents render stores

LERF_SCALE = 10.0


def encode_g(autoencoder, features: np.ndarray) -> np.ndarray:  # [n, D] -> [n, k]
    """g(f): the encoder MLP of an autoencoder artifact (`enc_<i>_w` (out, in), `enc_<i>_b`), ReLU
    between layers, none after the last, in float32 as torch computes it."""
    x = np.asarray(features, np.float32)
    layers = 0
    while f"enc_{layers}_w" in autoencoder:
        layers += 1
    for i in range(layers):
        w = np.asarray(autoencoder[f"enc_{i}_w"][...], np.float32)
        b = np.asarray(autoencoder[f"enc_{i}_b"][...], np.float32)
        x = x @ w.T + b
        if i < layers - 1:
            x = np.maximum(x, 0.0)
    return x


def _unit(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def lerf_relevancy(field: np.ndarray,  # [..., k]
                   positives: np.ndarray,  # [Q, k]
                   negatives: np.ndarray,  # [K, k]
                   scale: float = LERF_SCALE) -> np.ndarray:  # [Q, ...]
    """`semantic.relevancy.lerf_relevancy` in numpy: min over negatives of sigmoid(scale * (pos - neg))."""
    f = _unit(field)
    pos = f @ _unit(positives).T  # [..., Q]
    neg = f @ _unit(negatives).T  # [..., K]
    rel = (1.0 / (1.0 + np.exp(-scale * (pos[..., :, None] - neg[..., None, :])))).min(-1)
    return np.moveaxis(rel, -1, 0).astype(np.float32)


def contrast_set(query_text: np.ndarray, vocabulary_text: np.ndarray, vocabulary_field: np.ndarray,
                 canonical: np.ndarray, margin: float = 0.05) -> np.ndarray:
    """`semantic.query.contrast_set` in numpy: canonical negatives + the classes the query is not."""
    q = query_text / max(float(np.linalg.norm(query_text)), 1e-12)
    T = vocabulary_text / np.maximum(np.linalg.norm(vocabulary_text, axis=1, keepdims=True), 1e-12)
    sims = T @ q
    return np.concatenate([canonical, vocabulary_field[sims < sims.max() - margin]], 0)


def check_query(text: str) -> str:
    text = (text or "").strip()
    if not text:
        raise ValueError("query: the text is empty; give a phrase such as \"a soft couch\"")
    return text


def select_gaussians(latents: np.ndarray, query: np.ndarray, negatives: np.ndarray, threshold: float = 0.5,
                     opacities: np.ndarray | None = None, min_opacity: float = 0.0) -> np.ndarray:  # [N] bool
    keep = lerf_relevancy(latents, query[None], negatives)[0] > threshold
    if opacities is not None and min_opacity > 0:
        keep &= opacities > min_opacity
    return keep


def _components(cells: np.ndarray) -> np.ndarray:  # [M, 3] distinct i64 cells -> [M] component ids
    """26-connected components of occupied grid cells, labelled by their first cell in C order (as
    scipy.ndimage.label numbers them); numpy only, whose import costs less than scipy's."""
    dims = cells.max(0) + 3
    lin = ((cells[:, 0] + 1) * dims[1] + cells[:, 1] + 1) * dims[2] + cells[:, 2] + 1
    order = np.argsort(lin)
    lin_sorted = lin[order]
    a_idx, b_idx = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                if (dx, dy, dz) <= (0, 0, 0):
                    continue  # each pair once
                nb = lin + (dx * dims[1] + dy) * dims[2] + dz
                pos = np.clip(np.searchsorted(lin_sorted, nb), 0, len(lin) - 1)
                hit = lin_sorted[pos] == nb
                a_idx.append(np.flatnonzero(hit))
                b_idx.append(order[pos[hit]])
    a, b = np.concatenate(a_idx), np.concatenate(b_idx)
    label = lin.copy()
    while True:  # min-label propagation along the edges until nothing changes
        low = np.minimum(label[a], label[b])
        new = label.copy()
        np.minimum.at(new, a, low)
        np.minimum.at(new, b, low)
        if np.array_equal(new, label):
            return label
        label = new


def largest_cluster(means: np.ndarray,  # [N, 3]
                    selected: np.ndarray,  # [N] bool
                    cell_fraction: float = 0.03) -> np.ndarray:  # [N] bool
    """The selected Gaussians of the largest 26-connected cluster on a grid of cells sized a
    fraction of the scene's extent: the object a query localises, without the stray Gaussians
    elsewhere whose latent happens to match (never-seen Gaussians inside walls, floaters). Ties go
    to the cluster whose first cell comes first in C order."""
    sel = np.asarray(selected, bool)
    if not sel.any():
        return sel.copy()
    pts = np.asarray(means, np.float64)
    lo = pts.min(0)
    spread = np.percentile(pts, 99, axis=0) - np.percentile(pts, 1, axis=0)  # far floaters aside
    cell = max(float(spread.max()) * cell_fraction, 1e-6)
    ijk = np.floor((pts[sel] - lo) / cell).astype(np.int64)
    cells, point_cell = np.unique(ijk, axis=0, return_inverse=True)
    comp = _components(cells)  # np.unique sorts cells in C order, so a component's id is its first cell
    ids, point_comp = np.unique(comp[point_cell.reshape(-1)], return_inverse=True)
    biggest = np.bincount(point_comp.reshape(-1), minlength=len(ids)).argmax()
    out = np.zeros(len(pts), bool)
    out[np.flatnonzero(sel)[point_comp.reshape(-1) == biggest]] = True
    return out


def bounding_box(means: np.ndarray, selected: np.ndarray, trim: float = 0.02
                 ) -> tuple[list[float], list[float]] | None:
    """(low xyz, high xyz) of the selected centres, None when nothing is selected.

    The `trim` and `1 - trim` quantiles per axis rather than min/max: a few stray Gaussians far
    from the object (floaters whose latent happens to match) would otherwise span the room.
    """
    sel = np.asarray(selected, bool)
    if not sel.any():
        return None
    lo, hi = np.quantile(np.asarray(means, np.float64)[sel], [trim, 1.0 - trim], axis=0)
    return lo.tolist(), hi.tolist()

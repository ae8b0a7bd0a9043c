"""A tiny analytic scene for the CRR tests: a wall at z = 3 m split into two classes, with a square
panel floating in front of it at z = 2 m, seen by cameras translated along x (all looking +z).

Classes: 0 "wall" (x < 0 on the wall), 1 "door" (x >= 0 on the wall), 2 "painting" (the panel).
Depth and labels are exact per pixel centre; images are flat class colours plus a little noise.
"""

from __future__ import annotations

import numpy as np

from pipeline.stage import Outputs, memory_artifact

CLASS_NAMES = ["wall", "door", "painting"]
COLORS = np.array([[200, 60, 60], [60, 180, 60], [50, 60, 200]], np.float64)
WALL_Z, PANEL_Z, PANEL_HALF = 3.0, 2.0, 0.35


def camera(height: int, width: int, fx: float = 40.0) -> np.ndarray:
    return np.array([[fx, 0, (width - 1) / 2], [0, fx, (height - 1) / 2], [0, 0, 1.0]])


def render(K: np.ndarray, c2w: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(depth [H, W] f32, labels [H, W] i16) of one camera (c2w a pure translation)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    dx, dy = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    cx, cy = c2w[0, 3], c2w[1, 3]
    px, py = cx + dx * PANEL_Z, cy + dy * PANEL_Z
    on_panel = (np.abs(px) <= PANEL_HALF) & (np.abs(py) <= PANEL_HALF)
    wx = cx + dx * WALL_Z
    labels = np.where(on_panel, 2, np.where(wx < 0, 0, 1)).astype(np.int16)
    depth = np.where(on_panel, PANEL_Z, WALL_Z).astype(np.float32)
    return depth, labels


def make_scene(num_views: int = 4, height: int = 48, width: int = 64, spacing: float = 0.2, seed: int = 0,
               test_every: int = 0):
    """(ingest, depth) artifacts; views at x = (i - (n-1)/2) * spacing. test_every=k: every k-th view is test."""
    rng = np.random.default_rng(seed)
    K = camera(height, width)
    c2ws, depths, labels, images = [], [], [], []
    for i in range(num_views):
        c2w = np.eye(4)
        c2w[0, 3] = (i - (num_views - 1) / 2) * spacing
        d, lab = render(K, c2w, height, width)
        img = COLORS[lab] + rng.normal(0, 6, (height, width, 3))
        c2ws.append(c2w), depths.append(d), labels.append(lab), images.append(np.clip(img, 0, 255).astype(np.uint8))
    out = Outputs()
    out.add("images", np.stack(images), ("view", "y", "x", "rgb"))
    out.add("K", np.repeat(K[None], num_views, 0), ("view", "r", "c"))
    out.add("c2w", np.stack(c2ws), ("view", "r", "c"))
    out.add("depth", np.stack(depths), ("view", "y", "x"))
    out.add("labels", np.stack(labels), ("view", "y", "x"))
    out.add("class_names", np.asarray(CLASS_NAMES, dtype=object), ("class",))
    test = np.arange(0, num_views, test_every) if test_every else np.zeros(0, np.int64)
    out.add("train", np.setdiff1d(np.arange(num_views), test).astype(np.int64), ("train_view",))
    out.add("test", test.astype(np.int64), ("test_view",))
    out.attrs.update(format="synthetic", has_depth=True, has_labels=True, width=width, height=height,
                     num_views=num_views, background=None)
    dep = Outputs()
    dep.add("depth", np.stack(depths), ("view", "y", "x"))
    dep.add("valid", np.ones((num_views, height, width), bool), ("view", "y", "x"))
    dep.attrs["source"] = "dataset"
    return memory_artifact("ingest", out), memory_artifact("depth", dep)


def onehot_text(num_classes: int = 3, dim: int = 8) -> np.ndarray:
    """Orthonormal 'text embeddings' so a test knows every cosine exactly."""
    return np.eye(num_classes, dim, dtype=np.float32)


def features_artifact(feats: np.ndarray, text: np.ndarray, scale: int, temperature: float = 0.1):
    """A features artifact from given per-view features [N, fh, fw, D] (unit rows)."""
    from backends.scoring import classify

    lab, conf = classify(feats, text, temperature)
    out = Outputs()
    out.add("features", feats.astype(np.float16), ("view", "fy", "fx", "feat"))
    out.add("labels", lab, ("view", "fy", "fx"))
    out.add("confidence", conf, ("view", "fy", "fx"))
    out.add("text_embeddings", text, ("class", "feat"))
    out.attrs.update(backend="test", simulated=True, feature_dim=int(text.shape[1]), feature_scale=scale,
                     temperature=temperature)
    return memory_artifact("features", out)

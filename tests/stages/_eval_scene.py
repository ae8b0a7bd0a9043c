"""A tiny fake scene's upstream artifacts (ingest .. render) for the evaluate and report tests.

4 views of 24 x 32 px, classes wall / floor / chair, test views 1 and 3. The rendered labels are
the ground truth with one known mistake per test view, so every metric has a number to check.
"""

from __future__ import annotations

import numpy as np

from pipeline.stage import Inputs, Outputs, memory_artifact

H, W = 24, 32
CLASSES = ["wall", "floor", "chair"]
TEST = [1, 3]
TRAIN = [0, 2]


def gt_labels() -> np.ndarray:
    labels = np.zeros((4, H, W), np.int16)  # wall
    labels[:, 16:, :] = 1  # floor
    labels[:, 8:20, 10:20] = 2  # chair
    labels[:, 0:2, :] = -1  # an unlabelled band
    return labels


def predicted_labels() -> np.ndarray:
    pred = gt_labels()[TEST].astype(np.int16)
    pred[0, 8:12, 10:20] = 0  # view 1: the chair's top 40 px called wall
    pred[1, 20:24, 0:5] = 2  # view 3: 20 floor px called chair
    pred[:, 0:2, :] = 1  # unlabelled pixels: whatever they predict must not count
    return pred


def raw_labels() -> np.ndarray:
    """The VLM's labels at feature stride 2: the ground truth, with feature rows 4-5 called floor."""
    feat = gt_labels()[:, ::2, ::2].copy()
    feat[:, 4:6, :] = 1
    return feat


def crr_labels() -> np.ndarray:
    """CRR's labels: the ground truth with the chair's left 2 columns called wall, on the train views
    only; like the real stage, the held-out test views get none (-1)."""
    y = gt_labels().copy()
    y[:, 8:20, 10:12] = 0
    y[TEST] = -1
    return y


def _artifact(stage: str, arrays: dict, attrs: dict, duration: float):
    out = Outputs()
    for name, (data, dims) in arrays.items():
        out.add(name, data, dims)
    out.attrs.update(attrs)
    out.attrs["duration_s"] = duration
    return memory_artifact(stage, out)


def _look_from(angle: float) -> np.ndarray:  # OpenCV camera-to-world 5 units out, looking at the origin, z up
    eye = np.array([5 * np.cos(angle), 5 * np.sin(angle), 0.5])
    fwd = -eye / np.linalg.norm(eye)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([right, np.cross(fwd, right), fwd], 1)
    c2w[:3, 3] = eye
    return c2w


def images() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, size=(4, H, W, 3), dtype=np.uint8)


def upstream(has_labels: bool = True, simulated: bool = True) -> dict:
    rng = np.random.default_rng(1)
    labels = gt_labels() if has_labels else np.full((4, H, W), -1, np.int16)
    imgs = images()
    rendered = imgs[TEST].astype(np.int16)
    rendered[0] += 10  # view 1: uniform error of 10 -> 28.13 dB
    rendered = np.clip(rendered, 0, 255).astype(np.uint8)
    relevancy = np.zeros((2, 3, H, W), np.float16)
    for t, p in enumerate(predicted_labels()):
        for c in range(3):
            relevancy[t, c] = (p == c) * 0.8 + 0.1
    feat_labels = raw_labels()
    arts = {
        "ingest": _artifact("ingest", {
            "images": (imgs, ("view", "y", "x", "rgb")),
            "labels": (labels, ("view", "y", "x")),
            "class_names": (np.asarray(CLASSES, dtype=object), ("class",)),
            "train": (np.asarray(TRAIN, np.int64), ("train_view",)),
            "test": (np.asarray(TEST, np.int64), ("test_view",)),
            "c2w": (np.stack([_look_from(a) for a in np.linspace(0, 2 * np.pi, 4, endpoint=False)]), ("view", "r", "c")),
            "K": (np.tile(np.array([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]]), (4, 1, 1)), ("view", "r", "c")),
        }, {"format": "synthetic", "has_labels": has_labels, "has_depth": True, "width": W, "height": H,
            "num_views": 4, "background": None}, 0.5),
        "features": _artifact("features", {
            "labels": (feat_labels, ("view", "fy", "fx")),
            "class_names": (np.asarray(CLASSES, dtype=object), ("class",)),
            "text_embeddings": (np.eye(3, 8, dtype=np.float32), ("class", "feat")),
        }, {"backend": "simulated" if simulated else "clip", "simulated": simulated, "feature_dim": 8,
            "feature_scale": 2}, 1.25),
        "assign": _artifact("assign", {"labels": (crr_labels(), ("view", "y", "x"))}, {}, 2.0),
        "splat_rgb": _artifact("splat_rgb", {
            "means": (rng.normal(size=(50, 3)).astype(np.float32), ("gaussian", "xyz")),
            "log_scales": (np.full((50, 3), -2.0, np.float32), ("gaussian", "xyz")),
            "quats": (np.tile(np.float32([1, 0, 0, 0]), (50, 1)), ("gaussian", "wxyz")),
            "opacity_logits": (np.full(50, 2.0, np.float32), ("gaussian",)),
            "sh": (rng.normal(size=(50, 1, 3)).astype(np.float32), ("gaussian", "coeff", "rgb")),
            "loss": (np.linspace(1.0, 0.1, 40).astype(np.float32), ("iteration",)),
        }, {"test_psnr": 27.5, "test_ssim": 0.9, "num_gaussians": 50, "sh_degree": 0}, 10.0),
        "splat_semantic": _artifact("splat_semantic", {
            "latents": (rng.normal(size=(50, 6)).astype(np.float32), ("gaussian", "latent")),
            "loss": (np.geomspace(2.0, 0.2, 30).astype(np.float32), ("iteration",)),
        }, {"latent_dim": 6, "latent_mode": "autoencoder"}, 4.0),
        "autoencoder": _artifact("autoencoder", {
            "loss": (np.geomspace(1.0, 0.3, 12).astype(np.float32), ("epoch",)),
        }, {"latent_dim": 6, "mode": "3d"}, 3.0),
        "render": _artifact("render", {
            "labels": (predicted_labels(), ("test_view", "y", "x")),
            "rgb": (rendered, ("test_view", "y", "x", "rgb")),
            "relevancy": (relevancy, ("test_view", "class", "y", "x")),
            "gaussian_labels": (np.arange(50, dtype=np.int16) % 3, ("gaussian",)),
        }, {"render_ms": 3.5}, 0.75),
    }
    return arts


def inputs(**kw) -> Inputs:
    arts = upstream(**kw)
    return Inputs(arts, provenance={n: a.attrs for n, a in arts.items()})

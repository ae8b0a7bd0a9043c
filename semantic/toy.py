"""A tiny two-class scene for tests and benchmarks that must run without the real pipeline
upstream: every artifact `fuse` .. `render` reads, built in memory in well under a second.

The scene: a grid of round Gaussians on the plane z = 3, class 0 ("sofa", red) at x <= 0 and
class 1 ("lamp", blue) right of it, seen by cameras translated in x / y looking down +z.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

import raster
from gaussians.sh import C0 as SH_C0
from pipeline.stage import ArtifactView, Inputs, Outputs, memory_artifact
from semantic.rendering import Camera, Geometry


def _reference_render(geom, colors: Tensor, cam) -> Tensor:  # colors [N, C] -> [H, W, C]
    return raster.render(geom.means, geom.quats, geom.scales, geom.opacities, colors, cam.viewmat, cam.K,
                         cam.width, cam.height, None, backend="reference").image


def _art(stage: str, arrays: dict, attrs: dict | None = None) -> ArtifactView:
    out = Outputs()
    for name, (data, dims) in arrays.items():
        out.add(name, data, dims)
    out.attrs.update(attrs or {})
    return memory_artifact(stage, out)


def two_class_scene(feature_dim: int = 16, width: int = 32, height: int = 24, num_views: int = 6,
                    feature_noise: float = 0.3, seed: int = 0) -> dict[str, ArtifactView]:
    """ingest, sfm, depth, features, assign, splat_rgb of the toy scene (views 1 and 4 are test views)."""
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.linspace(-2.0, 2.0, 17), np.linspace(-1.5, 1.5, 13))
    means = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, 3.0)], 1).astype(np.float32)
    cls = (means[:, 0] > 0).astype(np.int64)
    N = len(means)
    colors = np.array([[0.9, 0.1, 0.1], [0.1, 0.2, 0.9]], np.float32)[cls]
    geometry = dict(means=means, log_scales=np.full((N, 3), np.log(0.15), np.float32),
                    quats=np.tile(np.array([1, 0, 0, 0], np.float32), (N, 1)),
                    opacity_logits=np.full(N, 2.5, np.float32),
                    sh=((colors - 0.5) / SH_C0)[:, None, :].astype(np.float32))
    fx = 0.9 * width / 2 / 2.0 * 3.0
    K = np.array([[fx, 0, (width - 1) / 2], [0, fx, (height - 1) / 2], [0, 0, 1]], np.float64)
    c2w = np.tile(np.eye(4), (num_views, 1, 1))
    c2w[:, 0, 3] = np.linspace(-0.4, 0.4, num_views)
    c2w[:, 1, 3] = 0.15 * np.sin(np.arange(num_views))
    g = {n: torch.as_tensor(a) for n, a in geometry.items()}
    geom = Geometry.from_raw(g["means"], g["log_scales"], g["quats"], g["opacity_logits"])
    onehot = torch.nn.functional.one_hot(torch.as_tensor(cls), 2).float()
    images, labels = [], []
    for v in range(num_views):
        cam = Camera(torch.as_tensor(np.linalg.inv(c2w[v]), dtype=torch.float32), torch.as_tensor(K, dtype=torch.float32), width, height)
        with torch.no_grad():
            rgb = _reference_render(geom, torch.as_tensor(colors), cam)
            occ = _reference_render(geom, onehot, cam)
        images.append((rgb.clamp(0, 1).numpy() * 255).astype(np.uint8))
        labels.append(np.where(occ.sum(-1).numpy() > 0.5, occ.argmax(-1).numpy(), -1).astype(np.int16))
    images, labels = np.stack(images), np.stack(labels)
    depth = np.where(labels >= 0, (3.0 - c2w[:, 2, 3])[:, None, None], np.nan).astype(np.float32)
    test = np.array([1, 4], np.int64)
    train = np.setdiff1d(np.arange(num_views), test)
    ingest = _art("ingest", dict(images=(images, ("view", "y", "x", "rgb")), K=(np.tile(K, (num_views, 1, 1)), ("view", "r", "c")),
                                 c2w=(c2w, ("view", "r", "c")), depth=(depth, ("view", "y", "x")),
                                 labels=(labels, ("view", "y", "x")), class_names=(np.array(["sofa", "lamp"]), ("class",)),
                                 train=(train, ("train_view",)), test=(test, ("test_view",))),
                  dict(format="toy", has_depth=True, has_labels=True, width=width, height=height,
                       num_views=num_views, background=[0.0, 0.0, 0.0]))
    # SfM points: the Gaussian centres, each tracked in every view it projects into.
    pts = means + rng.normal(0, 0.01, means.shape).astype(np.float32)
    ptr, tv, txy = [0], [], []
    for p in pts:
        for v in range(num_views):
            q = np.linalg.inv(c2w[v]) @ np.append(p, 1.0)
            u, w_ = K[0, 0] * q[0] / q[2] + K[0, 2], K[1, 1] * q[1] / q[2] + K[1, 2]
            if 0 <= u < width - 0.5 and 0 <= w_ < height - 0.5 and v in train[:2]:
                tv.append(v); txy.append((u, w_))
        ptr.append(len(tv))
    sfm = _art("sfm", dict(points=(pts, ("point", "xyz")), colors=((colors * 255).astype(np.uint8), ("point", "rgb")),
                           errors=(np.zeros(N, np.float32), ("point",)), track_ptr=(np.array(ptr, np.int64), ("point1",)),
                           track_view=(np.array(tv, np.int32), ("obs",)), track_xy=(np.array(txy, np.float32).reshape(-1, 2), ("obs", "xy"))),
               dict(num_points=N))
    depth_art = _art("depth", dict(depth=(np.nan_to_num(depth, nan=0.0), ("view", "y", "x")), valid=(labels >= 0, ("view", "y", "x"))),
                     dict(source="dataset"))
    T = rng.normal(size=(2, feature_dim)).astype(np.float32)
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    def noisy(base: np.ndarray) -> np.ndarray:
        f = base + feature_noise * rng.normal(size=base.shape).astype(np.float32) / np.sqrt(feature_dim)
        return f / np.linalg.norm(f, axis=-1, keepdims=True)
    flab = labels[:, ::2, ::2]
    raw = np.where(flab[..., None] >= 0, noisy(T[np.clip(flab, 0, 1)]), 0.0).astype(np.float16)
    features = _art("features", dict(features=(raw, ("view", "fy", "fx", "feat")), text_embeddings=(T, ("class", "feat")),
                                     labels=(flab, ("view", "fy", "fx")), confidence=(np.ones(flab.shape, np.float32), ("view", "fy", "fx"))),
                    dict(backend="toy", simulated=True, feature_dim=feature_dim, feature_scale=2))
    table = noisy(np.stack([T[0], T[1]])).astype(np.float16)
    # like the real stage: CRR labels on the train views only, none (-1) on the held-out test views
    y = labels.copy()
    y[test] = -1
    assign = _art("assign", dict(labels=(y, ("view", "y", "x")), feature_index=(y.astype(np.int32), ("view", "y", "x")),
                                 features=(table, ("row", "feat"))), dict(miou_2d_raw=1.0, miou_2d_crr=1.0))
    splat_rgb = _art("splat_rgb", {n: (a, ("gaussian",) + tuple(f"d{i}" for i in range(a.ndim - 1))) for n, a in geometry.items()},
                     dict(num_gaussians=N, sh_degree=0))
    return dict(ingest=ingest, sfm=sfm, depth=depth_art, features=features, assign=assign, splat_rgb=splat_rgb)


def gaussian_classes(scene: dict[str, ArtifactView]) -> np.ndarray:  # [N] 0 = sofa (x <= 0), 1 = lamp
    return (np.asarray(scene["splat_rgb"]["means"][...])[:, 0] > 0).astype(np.int64)


def inputs_for(scene: dict[str, ArtifactView], *stages: str) -> Inputs:
    return Inputs({s: scene[s] for s in stages})

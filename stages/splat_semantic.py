"""3DGS semantic fields (paper §4.4): a latent f in R^d on every Gaussian of `splat_rgb`.

f starts from g(M) of the nearest SfM point, is alpha-blended like colour into F, and is fitted on
the train views with L = lambda_2d * CE(cos(F, g(T)) / t, Y) + lambda_sem * L2(F, g(F2D_crr))
(+ L_color when `refine_geometry`), Adam lr 0.0025 on the latents. Geometry stays frozen by default.

`latent_mode` "full" is the Feature-3DGS-like baseline: no autoencoder, the field lives in D,
starts from M, and is fitted against T and F2D_crr directly; its time and memory per step are
recorded, and it stops with a StageError when its estimated memory exceeds `max_memory_gb`.

`latent_mode` "lift" is the training-free baseline (the idea of Occam's LGS): no autoencoder and no
fitting; each Gaussian's D-dim feature is the blending-weighted mean of the 2D features (assign's
table) of every train pixel it contributes to, sum_p w_i(p) f(p) / sum_p w_i(p), computed by one
forward and backward pass of the rasteriser per view (`lift_features`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.stage import Context, Inputs, Outputs, StageError
from pipeline.config import between, positive, non_negative, one_of

VERSION = 1
INPUTS = ("ingest", "splat_rgb", "sfm", "features", "fuse", "autoencoder", "assign")
from gaussians.params import STORED as GEOMETRY


@dataclass(frozen=True)
class Params:
    iterations: int = 1000
    """Adam steps, one random train view each (the paper gives no count; the field starts from g(M),
    so it needs far fewer than the 30k of RGB fitting; on the demo 1000 and 2000 score alike)."""
    lr: float = 0.0025
    """Adam learning rate of the latents (paper)."""
    lambda_2d: float = 1.0
    """Weight of CE(cos(F, g(T)), Y) (paper)."""
    lambda_sem: float = 1.0
    """Weight of L2(F, g(F2D_crr)) (paper)."""
    temperature: float = 0.1
    """Cosines are divided by it inside the CE (not in the paper; raw cosines give a flat softmax)."""
    latent_mode: str = "autoencoder"
    """"autoencoder": the d-dim field of econSG; "full": the field at the VLM's D, no autoencoder
    (Feature-3DGS-like baseline)."""
    refine_geometry: bool = False
    """Also optimise geometry and SH with L_color (L1), the paper's joint loss; off (the default, a
    departure): geometry of `splat_rgb` frozen. The joint refinement after the RGB fit lowered the
    novel-view PSNR of the demo-sized validation room (configs/val.yaml) by several dB for no
    mIoU gain beyond the validation intervals; both settings measured: README, "Where this departs
    from the paper"."""
    consensus_labels: bool = False
    """CE against multi-view consistent labels: the CRR labels Y of all train views are voted onto
    the Gaussians (by blending weight) and the per-Gaussian majority, rendered back, replaces each
    view's own Y (semantic/field.py `consensus_labels`). Not in the paper, which uses each view's Y;
    off reproduces that: per-view errors of Y that the other views outvote are then fitted. Both
    settings measured: README, "Where this departs from the paper"."""
    downsample: int = 1
    """Fit at every downsample-th pixel (1 = full resolution), for CPU budgets."""
    max_memory_gb: float = field(default=16.0, metadata={"key": False})
    """Refuse (StageError) when the estimated memory of one step exceeds this."""
    seed: int = 0
    """Seed of the view order."""


def estimate_step_bytes(num_gaussians: int, channels: int, pixels: int) -> int:
    """Field + grad + 2 Adam moments per Gaussian, and ~8 per-pixel buffers of the rendered field
    (forward, backward, logits, target) — the terms that grow with the channel count."""
    return 4 * channels * (4 * num_gaussians + 8 * pixels)


def lift_features(geom, views, table, init):
    """Training-free field [N, D]: blending-weighted mean of the train pixels' features per Gaussian
    (the gradient of sum_p <F(p), f(p)> with respect to the Gaussians' values is sum_p w_i(p) f(p));
    Gaussians no pixel reaches keep `init`. Rows are unit length."""
    import torch

    from semantic.rendering import render_channels

    n, D = geom.means.shape[0], table.shape[1]
    acc = torch.zeros(n, D + 1)
    for view in views:
        values = torch.zeros(n, D + 1, requires_grad=True)
        rendered = render_channels(geom, values, view.camera)
        idx = view.feature_index
        target = torch.zeros(*idx.shape, D + 1)
        ok = idx >= 0
        target[ok, :D] = table[idx[ok]].float()
        target[ok, D] = 1.0
        (rendered * target).sum().backward()
        acc += values.grad
    weight = acc[:, D:]
    out = torch.where(weight > 1e-8, acc[:, :D] / weight.clamp(min=1e-8), init)
    return out / out.norm(dim=1, keepdim=True).clamp(min=1e-12)


def run(params: Params, inputs: Inputs, ctx: Context) -> Outputs:
    import psutil
    import torch

    from semantic.field import TrainView, consensus_labels, fit_field, nearest_point_init
    from semantic.rendering import Camera, Geometry

    if params.latent_mode not in ("autoencoder", "full", "lift"):
        raise StageError(f"splat_semantic.latent_mode: expected 'autoencoder', 'full' or 'lift', got {params.latent_mode!r}")
    if params.downsample < 1:
        raise StageError(f"splat_semantic.downsample: expected >= 1, got {params.downsample}")
    ingest, rgb, sfm, features, fuse, ae, assign = (inputs[s] for s in INPUTS)
    raw = {n: torch.as_tensor(np.asarray(rgb[n][...], np.float32)) for n in GEOMETRY}
    N = raw["means"].shape[0]
    points = np.asarray(sfm["points"][...], np.float64)
    usable = np.asarray(fuse["observed"][...], bool)
    if params.latent_mode == "autoencoder":
        point_values = np.asarray(ae["point_latents"][...], np.float32)
        text = torch.as_tensor(np.asarray(ae["text_latents"][...], np.float32))
        table = torch.as_tensor(np.asarray(ae["feature_latents"][...], np.float32))
    else:
        point_values = np.asarray(fuse["features"][...], np.float32)
        text = torch.as_tensor(np.asarray(features["text_embeddings"][...], np.float32))
        table = torch.as_tensor(np.asarray(assign["features"][...], np.float32))
    if len(point_values) != len(points):
        raise StageError(f"autoencoder.point_latents: {len(point_values)} rows but sfm has {len(points)} points")
    k = point_values.shape[1]
    s = params.downsample
    W, H = (int(ingest.attrs["width"]) + s - 1) // s, (int(ingest.attrs["height"]) + s - 1) // s
    need_gb = estimate_step_bytes(N, k + (3 if params.refine_geometry else 0), W * H) / 2**30
    if need_gb > params.max_memory_gb:
        raise StageError(f"splat_semantic.max_memory_gb: a {params.latent_mode} field of {N} Gaussians x {k} channels "
                         f"at {W}x{H} needs ~{need_gb:.1f} GB per step, above the limit {params.max_memory_gb}")
    init = torch.as_tensor(nearest_point_init(raw["means"].numpy(), points, point_values, usable))
    train = np.asarray(ingest["train"][...], np.int64)
    if len(train) == 0:
        raise StageError("ingest.train: no train views to fit the semantic field on")
    views = []
    for v in train.tolist():
        image = None
        if params.refine_geometry:
            image = torch.as_tensor(np.asarray(ingest["images"][v])[::s, ::s].astype(np.float32) / 255.0)
        views.append(TrainView(Camera.from_ingest(ingest, v, s),
                               torch.as_tensor(np.asarray(assign["labels"][v])[::s, ::s].astype(np.int64)),
                               torch.as_tensor(np.asarray(assign["feature_index"][v])[::s, ::s].astype(np.int64)),
                               image))
    agree: list[float] = []
    gaussian_class = None
    if params.latent_mode == "lift":
        import time

        geom = Geometry.from_raw(raw["means"], raw["log_scales"], raw["quats"], raw["opacity_logits"])
        t0 = time.perf_counter()
        lifted = lift_features(geom, views, table, init)
        out = Outputs()
        out.add("latents", lifted.numpy().astype(np.float32), ("gaussian", "latent"))
        out.add("init_latents", init.numpy().astype(np.float32), ("gaussian", "latent"))
        out.attrs.update(latent_dim=int(k), latent_mode="lift", iterations=0, num_gaussians=int(N),
                         refined_geometry=False, lift_s=time.perf_counter() - t0, fit_width=W, fit_height=H)
        return out
    if params.consensus_labels:
        geom = Geometry.from_raw(raw["means"], raw["log_scales"], raw["quats"], raw["opacity_logits"])
        maps, gaussian_class = consensus_labels(geom, views, int(text.shape[0]))
        agree = [float((m[v.labels >= 0] == v.labels[v.labels >= 0]).float().mean()) for m, v in zip(maps, views)
                 if bool((v.labels >= 0).any())]
        ctx.log(f"consensus labels: {100 * float(np.mean(agree)):.1f}% of labelled train pixels keep their CRR label")
        views = [TrainView(v.camera, m, v.feature_index, v.image) for v, m in zip(views, maps)]
    bg = ingest.attrs.get("background")
    rss0 = psutil.Process().memory_info().rss
    result = fit_field(raw, init, views, table, text, params.iterations, params.lr, params.temperature,
                       params.lambda_2d, params.lambda_sem, params.refine_geometry, params.seed,
                       progress=lambda it: ctx.progress(it, total=params.iterations, desc="splat_semantic"),
                       background_rgb=torch.tensor(bg, dtype=torch.float32) if bg is not None else None)
    rss1 = psutil.Process().memory_info().rss
    out = Outputs()
    out.add("latents", result.values.numpy().astype(np.float32), ("gaussian", "latent"))
    out.add("init_latents", init.numpy().astype(np.float32), ("gaussian", "latent"))
    out.add("loss", np.asarray(result.loss, np.float32), ("iteration",))
    out.add("loss_ce", np.asarray(result.loss_ce, np.float32), ("iteration",))
    out.add("loss_sem", np.asarray(result.loss_sem, np.float32), ("iteration",))
    if gaussian_class is not None:
        out.add("consensus_class", gaussian_class.numpy().astype(np.int32), ("gaussian",))
    if result.geometry is not None:
        dims = {"means": ("gaussian", "xyz"), "log_scales": ("gaussian", "xyz"), "quats": ("gaussian", "wxyz"),
                "opacity_logits": ("gaussian",), "sh": ("gaussian", "coeff", "rgb")}
        for n in GEOMETRY:
            out.add(n, result.geometry[n].numpy(), dims[n])
    out.attrs.update(latent_dim=int(k), latent_mode=params.latent_mode, step_ms=result.step_ms,
                     iterations=params.iterations, num_gaussians=int(N), refined_geometry=params.refine_geometry,
                     estimated_step_memory_gb=float(need_gb), rss_growth_mb=float(max(rss1 - rss0, 0) / 2**20),
                     consensus_agreement=float(np.mean(agree)) if agree else None,
                     fit_width=W, fit_height=H,
                     # fitted on the CPU, whose rasteriser sums gradients in a fixed order
                     reproducible=True)
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {
    "iterations": between(1), "lr": positive(), "lambda_2d": non_negative(), "lambda_sem": non_negative(),
    "temperature": positive(), "latent_mode": one_of("autoencoder", "full", "lift"), "downsample": between(1),
    "max_memory_gb": positive(),
}

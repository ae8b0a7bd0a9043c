"""RGB 3D Gaussian Splatting (Kerbl et al. 2023): fit the scene's geometry and colour once.

Gaussians start at the SfM points (kNN scales, the point colours as SH DC) and, where the dataset
has depth (Replica, ScanNet, the synthetic room), at points lifted from the training views' depth
maps too (`init`); they are fitted to the training views with L1 + 0.2 D-SSIM, 3DGS's learning rates and adaptive density control (clone,
split, prune, opacity reset); every schedule is 3DGS's 30k-iteration schedule stretched to
`iterations`. Later stages take this geometry as fixed: a change to a semantic parameter never
refits colour. The test views are rendered and scored (PSNR, SSIM) but never fitted.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pipeline.stage import Context, Inputs, Outputs, StageError
from pipeline.config import between, positive, non_negative, unit, one_of

if TYPE_CHECKING:  # torch and the 3DGS code are imported where used: a cached run needs neither
    from gaussians.train import TrainConfig

VERSION = 1
INPUTS = ("ingest", "sfm")

_REF = 30_000  # the 3DGS reference run length; the *_frac defaults are its schedule


@dataclass(frozen=True)
class Params:
    iterations: int = 600
    """Optimisation steps (one training view each). 3DGS uses 30000; the CPU default keeps the
    demo inside its 5-minute budget. Raise it for quality: every schedule below scales with it."""
    sh_degree: int = 3
    """Highest SH degree of the view-dependent colour (0..3)."""
    sh_increase_frac: float = 1_000 / _REF
    """Raise the active SH degree by one every this fraction of the run (3DGS: every 1000 of 30000)."""
    lr_means_init: float = 1.6e-4
    """Initial position learning rate, times the scene extent (1.1 x camera-centre radius)."""
    lr_means_final: float = 1.6e-6
    """Final position learning rate, times the scene extent; log-linear decay over the run."""
    lr_sh_dc: float = 1e-2
    """Learning rate of the SH DC (base colour) coefficients. 3DGS: 2.5e-3 over 30000 steps; a
    run of a few hundred steps needs the faster rate (demo, 400 steps: +0.5 dB over 800 at 3DGS's)."""
    lr_sh_rest: float = 2.5e-3 / 20.0
    """Learning rate of the higher SH bands (3DGS: 2.5e-3 / 20)."""
    lr_opacity: float = 0.05
    """Learning rate of the opacity logits."""
    lr_scales: float = 1e-2
    """Learning rate of the log scales (3DGS: 5e-3 over 30000 steps; doubled for short runs)."""
    lr_quats: float = 1e-3
    """Learning rate of the rotation quaternions."""
    lambda_dssim: float = 0.2
    """Weight of D-SSIM in the loss (1 - lambda) L1 + lambda D-SSIM."""
    init_opacity: float = 0.1
    """Opacity of every Gaussian at initialisation."""
    init: str = "auto"
    """Initial Gaussians: 'sfm' (the SfM points, as 3DGS), 'depth' (the SfM points plus
    `init_depth_points` pixels of the training views lifted with the dataset's depth), or 'auto'
    ('depth' when ingest has depth, else 'sfm'). A dense start is what a short CPU run lacks: on the
    demo, 1000 steps reach 27.4 dB test PSNR from it against 24.7 dB from the 2.4k SfM points."""
    init_depth_points: int = 30_000
    """How many depth pixels 'depth' lifts, spread evenly over the training views (random pixels
    with valid depth, seeded by `seed`); capped so the start stays within `max_gaussians`."""
    densify_from_frac: float = 500 / _REF
    """Density control starts after this fraction of the run (3DGS: iteration 500 of 30000)."""
    densify_until_frac: float = 15_000 / _REF
    """Density control and opacity resets stop after this fraction (3DGS: 15000 of 30000)."""
    densify_interval_frac: float = 100 / _REF
    """Density control runs every this fraction of the run (3DGS: every 100 iterations)."""
    densify_min_interval: int = 10
    """Lower bound on the densification interval in iterations, so the gradient statistics of a
    short run still average over several views."""
    opacity_reset_frac: float = 0.0
    """Opacities are reset to 0.01 every this fraction of the run; 0 disables. 3DGS: 0.1 (every
    3000 of 30000); a short run has too few steps between resets to recover, so it is off."""
    densify_grad_threshold: float = 2e-4
    """Mean view-space positional gradient (NDC units) above which a Gaussian is cloned or split."""
    percent_dense: float = 0.01
    """Gaussians larger than this fraction of the scene extent are split, smaller ones cloned."""
    min_opacity: float = 0.005
    """Gaussians less opaque than this are pruned at each density-control step."""
    max_world_size: float = 0.1
    """After the first opacity reset, Gaussians larger than this fraction of the extent are pruned."""
    max_gaussians: int = 30_000
    """Cap on the number of Gaussians (0 = none); growth keeps the highest-gradient candidates."""
    random_background: bool = False
    """Render training views over a random colour (only for scenes whose images have no
    background, i.e. ingest's `background` is null): it penalises see-through regions."""
    seed: int = 0
    """Seed of the view order, the split samples and the random backgrounds."""


def _train_config(p: Params) -> TrainConfig:
    from gaussians.train import TrainConfig

    return TrainConfig(
        iterations=p.iterations, lr_means_init=p.lr_means_init, lr_means_final=p.lr_means_final,
        lr_sh_dc=p.lr_sh_dc, lr_sh_rest=p.lr_sh_rest, lr_opacity=p.lr_opacity, lr_scales=p.lr_scales,
        lr_quats=p.lr_quats, lambda_dssim=p.lambda_dssim, sh_degree=p.sh_degree, sh_increase_frac=p.sh_increase_frac,
        densify_from_frac=p.densify_from_frac, densify_until_frac=p.densify_until_frac,
        densify_interval_frac=p.densify_interval_frac, densify_min_interval=p.densify_min_interval,
        opacity_reset_frac=p.opacity_reset_frac, densify_grad_threshold=p.densify_grad_threshold,
        percent_dense=p.percent_dense, min_opacity=p.min_opacity, max_world_size=p.max_world_size,
        max_gaussians=p.max_gaussians, random_background=p.random_background, seed=p.seed,
    )


INITS = ("auto", "sfm", "depth")


def check_params(p: Params) -> None:
    if p.init not in INITS:
        raise StageError(f"splat_rgb.init: expected one of {', '.join(INITS)}, got {p.init!r}")
    if p.init_depth_points < 0:
        raise StageError(f"splat_rgb.init_depth_points: expected a count >= 0, got {p.init_depth_points}")
    if p.iterations < 1:
        raise StageError(f"splat_rgb.iterations: expected a positive count, got {p.iterations}")
    if not 0 <= p.sh_degree <= 3:
        raise StageError(f"splat_rgb.sh_degree: expected 0..3, got {p.sh_degree}")
    if not 0.0 <= p.lambda_dssim <= 1.0:
        raise StageError(f"splat_rgb.lambda_dssim: expected a weight in [0, 1], got {p.lambda_dssim}")
    if not 0.0 < p.init_opacity < 1.0:
        raise StageError(f"splat_rgb.init_opacity: expected a value in (0, 1), got {p.init_opacity}")


def _views(ingest, index: np.ndarray, device: str):
    """Images [V, H, W, 3] float, viewmats [V, 4, 4], K [V, 3, 3] of the given ingest views."""
    import torch

    images = np.stack([np.asarray(ingest["images"][int(i)]) for i in index]) if len(index) else None
    c2w = np.asarray(ingest["c2w"][...], dtype=np.float64)[index]
    K = np.asarray(ingest["K"][...], dtype=np.float64)[index]
    if images is None:
        h, w = int(ingest.attrs["height"]), int(ingest.attrs["width"])
        images = np.zeros((0, h, w, 3), np.uint8)
    viewmats = np.linalg.inv(c2w) if len(index) else np.zeros((0, 4, 4))
    as_t = lambda a: torch.as_tensor(a, dtype=torch.float32, device=device)  # noqa: E731
    return as_t(images.astype(np.float32) / 255.0), as_t(viewmats), as_t(K)


def depth_points(ingest, train: np.ndarray, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """`count` random pixels with valid depth, spread evenly over the training views, lifted to
    world points -> (points [P, 3] float32, colours [P, 3] u8)."""
    from geometry.cameras import lift

    rng = np.random.default_rng(seed)
    c2w_all = np.asarray(ingest["c2w"][...], dtype=np.float64)
    K_all = np.asarray(ingest["K"][...], dtype=np.float64)
    per_view = np.diff(np.linspace(0, count, len(train) + 1).round().astype(np.int64))
    points, colors = [], []
    for v, n in zip(train.tolist(), per_view.tolist()):
        depth = np.asarray(ingest["depth"][v], dtype=np.float64)
        ys, xs = np.nonzero(np.isfinite(depth) & (depth > 0))
        if n <= 0 or len(ys) == 0:
            continue
        pick = rng.choice(len(ys), size=min(n, len(ys)), replace=False)
        ys, xs = ys[pick], xs[pick]
        z = depth[ys, xs]
        points.append(lift(xs.astype(np.float64), ys.astype(np.float64), z, K_all[v], c2w_all[v]))
        colors.append(np.asarray(ingest["images"][v])[ys, xs])
    if not points:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    return np.concatenate(points).astype(np.float32), np.concatenate(colors).astype(np.uint8)


def initial_points(params: Params, ingest, sfm, train: np.ndarray, log) -> tuple[np.ndarray, np.ndarray]:
    """The points the Gaussians start from (see `Params.init`) -> (points [P, 3], colours [P, 3] u8)."""
    points = np.asarray(sfm["points"][...], dtype=np.float32)
    colors = np.asarray(sfm["colors"][...])
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 4:
        raise StageError(f"sfm.points: expected at least 4 points of shape (P, 3), got {points.shape}")
    if not np.isfinite(points).all():
        raise StageError("sfm.points: expected finite coordinates, found NaN or inf")
    has_depth = bool(ingest.attrs.get("has_depth", False))
    mode = ("depth" if has_depth else "sfm") if params.init == "auto" else params.init
    if mode == "sfm":
        return points, colors
    if not has_depth:
        raise StageError("splat_rgb.init: 'depth' needs depth maps, but this scene's ingest has none "
                         "(has_depth false); use 'sfm' or 'auto'")
    count = params.init_depth_points
    if params.max_gaussians > 0:
        count = min(count, max(params.max_gaussians - len(points), 0))
    extra, extra_colors = depth_points(ingest, train, count, params.seed)
    log(f"init: {len(points)} SfM points + {len(extra)} depth points")
    if colors.dtype != np.uint8:
        colors = np.clip(np.round(np.asarray(colors, np.float64) * 255.0), 0, 255).astype(np.uint8)
    return np.concatenate([points, extra]), np.concatenate([colors, extra_colors])


def run(params: Params, inputs: Inputs, ctx: Context) -> Outputs:
    import torch

    from gaussians.model import GaussianModel
    from gaussians.train import NonFiniteError, evaluate, fit

    check_params(params)
    ingest, sfm = inputs["ingest"], inputs["sfm"]
    device = ctx.device if ctx.device else "cpu"
    train = np.asarray(ingest["train"][...], dtype=np.int64)
    test = np.asarray(ingest["test"][...], dtype=np.int64)
    if len(train) == 0:
        raise StageError("ingest.train: expected at least one training view, got none")
    points, colors = initial_points(params, ingest, sfm, train, ctx.log)
    bg_attr = ingest.attrs.get("background")
    background = None if bg_attr is None else torch.tensor([float(c) for c in bg_attr], device=device)
    if params.random_background and background is not None:
        raise StageError("splat_rgb.random_background: the images are composited on a fixed background "
                         f"{list(bg_attr)}; a random one needs images without one (ingest background null)")

    images, viewmats, Ks = _views(ingest, train, device)
    model = GaussianModel.from_points(points, colors, params.sh_degree, params.init_opacity).to(device)
    steps = lambda it: ctx.progress(it, total=params.iterations, desc="splat_rgb", unit="it")  # noqa: E731
    try:
        result = fit(model, images, viewmats, Ks, _train_config(params), background=background, progress=steps)
    except NonFiniteError as err:
        raise StageError(f"splat_rgb: {err} (of {params.iterations}); try lower splat_rgb.lr_* values") from err
    del images

    model.active_sh_degree = params.sh_degree
    test_images, test_viewmats, test_Ks = _views(ingest, test, device)
    renders, test_psnr, test_ssim = evaluate(model, test_images, test_viewmats, test_Ks, background)

    ctx.log(f"{model.num_gaussians} Gaussians; test PSNR {test_psnr:.2f} dB, SSIM {test_ssim:.4f}")
    out = Outputs()
    arrays = model.to_arrays()
    out.add("means", arrays["means"], ("gaussian", "xyz"))
    out.add("log_scales", arrays["log_scales"], ("gaussian", "xyz"))
    out.add("quats", arrays["quats"], ("gaussian", "wxyz"))
    out.add("opacity_logits", arrays["opacity_logits"], ("gaussian",))
    out.add("sh", arrays["sh"], ("gaussian", "coeff", "rgb"))
    out.add("loss", np.asarray(result.loss, np.float32), ("iteration",))
    out.add("test_renders", np.round(renders.cpu().numpy() * 255.0).astype(np.uint8), ("test_view", "y", "x", "rgb"))
    out.attrs.update(
        test_psnr=None if len(test) == 0 else round(test_psnr, 4),
        test_ssim=None if len(test) == 0 else round(test_ssim, 5),
        num_gaussians=model.num_gaussians,
        sh_degree=params.sh_degree,
        # the CPU rasteriser sums gradients in a fixed order; gsplat's CUDA backward uses float atomics
        reproducible=not str(device).startswith("cuda"),
    )
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {
    "iterations": between(1), "sh_degree": between(0, 3), "sh_increase_frac": unit(),
    "lr_means_init": non_negative(), "lr_means_final": non_negative(), "lr_sh_dc": non_negative(),
    "lr_sh_rest": non_negative(), "lr_opacity": non_negative(), "lr_scales": non_negative(),
    "lr_quats": non_negative(), "lambda_dssim": unit(), "init_opacity": between(0, 1, lo_open=True, hi_open=True),
    "init": one_of(*INITS), "init_depth_points": non_negative(), "densify_from_frac": unit(),
    "densify_until_frac": unit(), "densify_interval_frac": unit(), "densify_min_interval": between(1),
    "opacity_reset_frac": unit(), "densify_grad_threshold": non_negative(), "percent_dense": positive(),
    "min_opacity": unit(), "max_world_size": positive(), "max_gaussians": non_negative(),
}

"""RGB 3D Gaussian Splatting (Kerbl et al. 2023): fit the scene's geometry and colour once.

Gaussians start at the SfM points (kNN scales, the point colours as SH DC) and, where the dataset
has depth (Replica, ScanNet, the synthetic room), at points lifted from the training views' depth
maps too (`init`); they are fitted to the training views with L1 + 0.2 D-SSIM, 3DGS's learning rates and adaptive density control (clone,
split, prune, opacity reset); every schedule is 3DGS's 30k-iteration schedule stretched to
`iterations`. Later stages take this geometry as fixed: a change to a semantic parameter never
refits colour. The test views are rendered and scored (PSNR, SSIM) but never fitted.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.stage import Context, Inputs, Outputs, StageError
from pipeline.config import between, positive, non_negative, unit, one_of

from gaussians.config import TrainConfig  # torch-free: the 3DGS code itself is imported where used

CPU_TRAIN = TrainConfig(iterations=600, lr_sh_dc=1e-2, lr_scales=1e-2, densify_min_interval=10,
                        opacity_reset_frac=0.0, max_gaussians=30_000)

VERSION = 1
INPUTS = ("ingest", "sfm")



@dataclass(frozen=True)
class Params:
    train: TrainConfig = field(default_factory=lambda: CPU_TRAIN)
    """The 3DGS fit (`gaussians/config.py` TrainConfig: one help text per field there; set them as
    `splat_rgb.train.iterations` ...). The CPU defaults depart from 3DGS's where a short run gains:
    iterations 600 (3DGS 30000: the demo sets 1500 to stay inside its time budget), lr_sh_dc 1e-2
    (2.5e-3), lr_scales 1e-2 (5e-3),
    densify_min_interval 10 (1: the gradient statistics of a short run still average over several
    views), opacity_reset_frac 0 (0.1: a short run has too few steps between resets to recover),
    max_gaussians 30000 (no cap)."""
    init_opacity: float = 0.1
    """Opacity of every Gaussian at initialisation."""
    init: str = "auto"
    """Initial Gaussians: 'sfm' (the SfM points, as 3DGS), 'depth' (the SfM points plus
    `init_depth_points` pixels of the training views lifted with the dataset's depth), or 'auto'
    ('depth' when ingest has depth, else 'sfm'). A dense start is what a short CPU run lacks; both
    starts measured: README, "Where this departs from the paper"."""
    init_depth_points: int = 30_000
    """How many depth pixels 'depth' lifts, spread evenly over the training views (random pixels
    with valid depth, seeded by `seed`); capped so the start stays within `max_gaussians`."""



INITS = ("auto", "sfm", "depth")


def check_params(p: Params) -> None:
    """Rules across fields; the nested fit's ranges too, for a run that did not come through a config."""
    from pipeline.config import ConfigError, check_values

    try:
        check_values(p.train, "splat_rgb.train")
    except ConfigError as exc:
        raise StageError(str(exc)) from None
    if p.init not in INITS:
        raise StageError(f"splat_rgb.init: expected one of {', '.join(INITS)}, got {p.init!r}")
    if p.init_depth_points < 0:
        raise StageError(f"splat_rgb.init_depth_points: expected a count >= 0, got {p.init_depth_points}")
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
    if params.train.max_gaussians > 0:
        count = min(count, max(params.train.max_gaussians - len(points), 0))
    extra, extra_colors = depth_points(ingest, train, count, params.train.seed)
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
    if params.train.random_background and background is not None:
        raise StageError("splat_rgb.random_background: the images are composited on a fixed background "
                         f"{list(bg_attr)}; a random one needs images without one (ingest background null)")

    images, viewmats, Ks = _views(ingest, train, device)
    model = GaussianModel.from_points(points, colors, params.train.sh_degree, params.init_opacity).to(device)
    steps = lambda it: ctx.progress(it, total=params.train.iterations, desc="splat_rgb", unit="it")  # noqa: E731
    try:
        result = fit(model, images, viewmats, Ks, params.train, background=background, progress=steps)
    except NonFiniteError as err:
        raise StageError(f"splat_rgb: {err} (of {params.train.iterations}); try lower splat_rgb.train.lr_* values") from err
    del images

    model.active_sh_degree = params.train.sh_degree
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
        sh_degree=params.train.sh_degree,
        # the CPU rasteriser sums gradients in a fixed order; gsplat's CUDA backward uses float atomics
        reproducible=not str(device).startswith("cuda"),
    )
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {
    "init_opacity": between(0, 1, lo_open=True, hi_open=True), "init": one_of(*INITS),
    "init_depth_points": non_negative(),
}  # the fit's own fields: gaussians/config.py TrainConfig.RANGES

"""Per-view depth for lifting 2D features into 3D (paper §4.2 step b) and for occlusion tests.

Three sources, in order of preference when `source` is "auto":

- "dataset": the capture's own depth (Replica, ScanNet, the synthetic room);
- "patchmatch": COLMAP's patch-match multi-view stereo with the ingested poses and the SfM points
  (needs pycolmap built with CUDA; never attempted on a CPU);
- "render": the expected depth of the fitted RGB Gaussians (`splat_rgb`), sum_i w_i z_i / alpha,
  trusted where the accumulated alpha exceeds `min_alpha` — so a pose-only capture runs on a CPU.

Depth is camera z in metres; `valid` marks the pixels to trust and `depth` is NaN everywhere else,
so the two always agree. Frames are produced one at a time.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from pipeline.stage import Context, Inputs, Outputs, StageError
from pipeline.config import between, non_negative, one_of

VERSION = 1
INPUTS = ("ingest", "sfm", "splat_rgb")

SOURCES = ("auto", "dataset", "render", "patchmatch")


@dataclass(frozen=True)
class Params:
    source: str = "auto"
    """Where depth comes from: 'dataset', 'patchmatch', 'render', or 'auto' (the dataset's when
    ingest has depth, else patch-match when CUDA is available, else rendered from splat_rgb)."""
    min_alpha: float = 0.5
    """render: a pixel's depth is valid where the Gaussians' accumulated alpha exceeds this."""
    near: float = 0.01
    """render: Gaussians closer to the camera than this (metres, camera z) are culled."""
    patchmatch_max_image_size: int = -1
    """patchmatch: longest side COLMAP's stereo works at (-1: full resolution); depth is resized
    back to the ingest resolution."""
    patchmatch_window_radius: int = 5
    """patchmatch: half-size of the photo-consistency window in pixels (COLMAP default)."""
    patchmatch_num_iterations: int = 5
    """patchmatch: propagation iterations (COLMAP default)."""
    patchmatch_geom_consistency: bool = True
    """patchmatch: enforce multi-view geometric consistency and keep the geometric depth maps."""
    patchmatch_min_num_consistent: int = 2
    """patchmatch: a depth survives filtering when this many source views agree (COLMAP default)."""


def inputs_for(params: Params) -> tuple[str, ...]:
    """The artifacts this source reads: the dataset's depth needs only ingest, patch-match the SfM
    points too, rendering the fitted Gaussians; 'auto' (resolved on the data) may need any. So a
    config that says `source: dataset` neither waits for nor is invalidated by `splat_rgb`."""
    return {"dataset": ("ingest",), "patchmatch": ("ingest", "sfm"),
            "render": ("ingest", "splat_rgb")}.get(params.source, INPUTS)


def _cuda_patchmatch_available() -> bool:
    try:
        import pycolmap
        import torch
    except ImportError:
        return False
    return bool(getattr(pycolmap, "has_cuda", False)) and torch.cuda.is_available()


def resolve_source(params: Params, ingest) -> str:
    """The source `auto` picks for this ingest on this machine (an explicit source is checked)."""
    if params.source not in SOURCES:
        raise StageError(f"depth.source: expected one of {SOURCES}, got {params.source!r}")
    has_depth = bool(ingest.attrs.get("has_depth", False)) and "depth" in ingest
    if params.source == "dataset" and not has_depth:
        raise StageError("depth.source: 'dataset' needs depth in ingest, but ingest.attrs.has_depth is false")
    if params.source == "patchmatch" and not _cuda_patchmatch_available():
        raise StageError("depth.source: 'patchmatch' needs CUDA and a pycolmap built with CUDA "
                         "(pycolmap.has_cuda); use 'render' on a CPU")
    if params.source != "auto":
        return params.source
    if has_depth:
        return "dataset"
    return "patchmatch" if _cuda_patchmatch_available() else "render"


class _Frames:
    """Produces (depth, valid) per view once; `valid` masks are kept (small) so the `valid`
    stream can follow the `depth` stream without a second render, and per-view statistics are
    recorded into `stats` as frames go by."""

    def __init__(self, num_views: int, compute: Callable[[int], tuple[np.ndarray, np.ndarray]],
                 stats: dict[str, Any]):
        self.num_views = num_views
        self.compute = compute
        self.stats = stats
        self.valid: dict[int, np.ndarray] = {}
        self.valid_fraction = [0.0] * num_views
        self.median_depth: list[float | None] = [None] * num_views

    def _frame(self, view: int) -> np.ndarray:
        depth, valid = self.compute(view)
        valid = valid & np.isfinite(depth) & (depth > 0)
        depth = np.where(valid, depth, np.nan).astype(np.float32)
        self.valid[view] = valid
        self.valid_fraction[view] = float(valid.mean())
        self.median_depth[view] = float(np.median(depth[valid])) if valid.any() else None
        return depth

    def depth_frames(self) -> Iterator[np.ndarray]:
        # the runner wraps streamed frames in its own progress bar
        for view in range(self.num_views):
            yield self._frame(view)
        # attrs are written after the arrays, so the figures are complete when they are stored
        finite = [d for d in self.median_depth if d is not None]
        self.stats.update(
            valid_fraction=float(np.mean(self.valid_fraction)),
            valid_fraction_per_view=list(self.valid_fraction),
            median_depth_per_view=list(self.median_depth),
            depth_median=float(np.median(finite)) if finite else None,
        )

    def valid_frames(self) -> Iterator[np.ndarray]:
        for view in range(self.num_views):
            if view not in self.valid:
                self._frame(view)
            yield self.valid.pop(view)


def _dataset_depth(ingest) -> Callable[[int], tuple[np.ndarray, np.ndarray]]:
    depth = ingest["depth"]

    def compute(view: int) -> tuple[np.ndarray, np.ndarray]:
        d = np.asarray(depth[view], dtype=np.float32)
        return d, np.isfinite(d) & (d > 0)

    return compute


def _render_depth(params: Params, inputs: Inputs, ingest, ctx: Context) -> Callable[[int], tuple[np.ndarray, np.ndarray]]:
    import torch

    from raster import render

    if "splat_rgb" not in inputs:
        raise StageError("depth.source: 'render' needs the splat_rgb artifact among the inputs")
    splat = inputs["splat_rgb"]
    from gaussians.params import GEOMETRY

    for name in GEOMETRY:
        if name not in splat:
            raise StageError(f"splat_rgb.{name}: missing array; depth 'render' needs means, log_scales, quats, opacity_logits")
    device = torch.device(ctx.device if ctx.device.startswith("cuda") and torch.cuda.is_available() else "cpu")

    def tensor(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=np.float32), device=device)

    means = tensor(splat.np("means"))  # [N, 3]
    if len(means) == 0:
        raise StageError("splat_rgb.means: no Gaussians to render depth from")
    scales = torch.exp(tensor(splat.np("log_scales")))  # [N, 3]
    quats = tensor(splat.np("quats"))  # [N, 4] wxyz
    opacities = torch.sigmoid(tensor(splat.np("opacity_logits")))  # [N]
    if not all(torch.isfinite(t).all() for t in (means, scales, quats, opacities)):
        raise StageError("splat_rgb: non-finite Gaussian parameters; refit splat_rgb")
    # depth is colour-blind: one constant channel keeps the rasteriser's work minimal
    colors = torch.ones((len(means), 1), device=device)  # [N, 1]
    K_all = np.asarray(ingest.np("K"), dtype=np.float64)
    c2w_all = np.asarray(ingest.np("c2w"), dtype=np.float64)
    height, width = ingest["images"].shape[1:3]

    def compute(view: int) -> tuple[np.ndarray, np.ndarray]:
        if not np.isfinite(c2w_all[view]).all():
            raise StageError(f"ingest.c2w[{view}]: depth 'render' needs a finite pose for every view")
        viewmat = tensor(np.linalg.inv(c2w_all[view]))  # [4, 4]
        with torch.no_grad():
            res = render(means, quats, scales, opacities, colors, viewmat, tensor(K_all[view]), width, height,
                         near=params.near)
        alpha = res.alpha.cpu().numpy()
        return res.depth.cpu().numpy().astype(np.float32), alpha > params.min_alpha

    return compute


# -- patch-match (CUDA) ------------------------------------------------------------------------

def patchmatch_workspace(ingest, sfm, views: np.ndarray, root: Path) -> Path:
    """A COLMAP dense workspace for `views` (full ingest indices) under `root`: the images, a
    sparse model with the ingested cameras and the SfM points observed in those views, undistorted
    (a no-op for pinhole) into root/dense with its stereo configuration. Returns root/dense."""
    import cv2
    import pycolmap

    from geometry.cameras import COLMAP_PIXEL_OFFSET, colmap_from_c2w, colmap_pinhole_params

    image_dir = root / "images"
    sparse_dir = root / "sparse"
    image_dir.mkdir(parents=True)
    sparse_dir.mkdir()
    K = np.asarray(ingest.np("K"), dtype=np.float64)
    c2w = np.asarray(ingest.np("c2w"), dtype=np.float64)
    images = ingest["images"]
    height, width = images.shape[1:3]

    ptr = np.asarray(sfm.np("track_ptr"))
    track_view = np.asarray(sfm.np("track_view"))
    track_xy = np.asarray(sfm.np("track_xy"), dtype=np.float64)
    points = np.asarray(sfm.np("points"), dtype=np.float64)
    colors = np.asarray(sfm.np("colors"), dtype=np.uint8)

    reconstruction = pycolmap.Reconstruction()
    image_id_of: dict[int, int] = {}
    point2d_index = np.full(len(track_view), -1, dtype=np.int64)
    for i, view in enumerate(views.tolist(), start=1):
        cv2.imwrite(str(image_dir / f"{view:06d}.png"), np.ascontiguousarray(np.asarray(images[view])[..., ::-1]))
        camera = pycolmap.Camera.create_from_model_name(i, "PINHOLE", 1.0, width, height)
        camera.params = colmap_pinhole_params(K[view])
        reconstruction.add_camera_with_trivial_rig(camera)
        obs = np.flatnonzero(track_view == view)
        point2d_index[obs] = np.arange(len(obs))
        image = pycolmap.Image(name=f"{view:06d}.png", keypoints=track_xy[obs] + COLMAP_PIXEL_OFFSET,
                               camera_id=i, image_id=i)
        R_cw, t_cw = colmap_from_c2w(c2w[view])
        reconstruction.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R_cw), t_cw))
        image_id_of[view] = i
    in_views = np.isin(track_view, views)
    for p in range(len(points)):
        obs = np.arange(ptr[p], ptr[p + 1])
        obs = obs[in_views[obs]]
        if len(obs) < 2:
            continue
        track = pycolmap.Track([pycolmap.TrackElement(image_id_of[int(track_view[o])], int(point2d_index[o])) for o in obs])
        reconstruction.add_point3D(points[p], track, colors[p])
    reconstruction.write(str(sparse_dir))
    dense = root / "dense"
    pycolmap.undistort_images(str(dense), str(sparse_dir), str(image_dir))
    return dense


def _patchmatch_depth(params: Params, inputs: Inputs, ingest, ctx: Context, tmp: Path) -> Callable[[int], tuple[np.ndarray, np.ndarray]]:
    import cv2
    import pycolmap

    train = np.asarray(ingest.np("train"), dtype=np.int64)
    height, width = ingest["images"].shape[1:3]
    dense = patchmatch_workspace(ingest, inputs["sfm"], train, tmp)
    options = pycolmap.PatchMatchOptions()
    options.max_image_size = params.patchmatch_max_image_size
    options.window_radius = params.patchmatch_window_radius
    options.num_iterations = params.patchmatch_num_iterations
    options.geom_consistency = params.patchmatch_geom_consistency
    options.filter_min_num_consistent = params.patchmatch_min_num_consistent
    ctx.log(f"depth: COLMAP patch-match stereo on {len(train)} training views")
    pycolmap.patch_match_stereo(str(dense), options=options)
    kind = "geometric" if params.patchmatch_geom_consistency else "photometric"
    train_set = set(train.tolist())

    def compute(view: int) -> tuple[np.ndarray, np.ndarray]:
        path = dense / "stereo" / "depth_maps" / f"{view:06d}.png.{kind}.bin"
        if view not in train_set or not path.exists():
            # test views are never seen by stereo; a missing map means COLMAP found no sources
            return np.full((height, width), np.nan, np.float32), np.zeros((height, width), bool)
        depth_map = pycolmap.DepthMap()
        depth_map.read(str(path))
        d = depth_map.to_array().astype(np.float32)
        if d.shape != (height, width):
            d = cv2.resize(d, (width, height), interpolation=cv2.INTER_NEAREST)
        return d, d > 0

    return compute


def run(params: Params, inputs: Inputs, ctx: Context) -> Outputs:
    ingest = inputs["ingest"]
    source = resolve_source(params, ingest)
    if not 0.0 <= params.min_alpha < 1.0:
        raise StageError(f"depth.min_alpha: expected a value in [0, 1), got {params.min_alpha}")
    num_views, height, width = ingest["images"].shape[:3]
    out = Outputs()
    out.attrs["source"] = source

    if source == "patchmatch":
        # stereo runs on all views at once; its workspace must outlive the streams, so the
        # finished maps are read into memory here and the workspace is removed
        with tempfile.TemporaryDirectory(prefix="econsg-depth-") as tmp:
            compute = _patchmatch_depth(params, inputs, ingest, ctx, Path(tmp))
            maps = [compute(v) for v in range(num_views)]
        compute = lambda view: maps[view]  # noqa: E731
    elif source == "dataset":
        compute = _dataset_depth(ingest)
    else:
        compute = _render_depth(params, inputs, ingest, ctx)
        out.attrs["min_alpha"] = params.min_alpha

    frames = _Frames(num_views, compute, out.attrs)
    out.stream("depth", (num_views, height, width), np.float32, ("view", "y", "x"), frames.depth_frames())
    out.stream("valid", (num_views, height, width), np.bool_, ("view", "y", "x"), frames.valid_frames())
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {
    "source": one_of(*SOURCES), "min_alpha": between(0, 1, hi_open=True),
    "near": non_negative(), "patchmatch_window_radius": between(1), "patchmatch_num_iterations": between(1),
    "patchmatch_min_num_consistent": non_negative(),
}

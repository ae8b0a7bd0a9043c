"""The bridge from a Gaussian scene to `raster.render`: geometry in its activated form, cameras,
and view-dependent colour from SH. Latents are rendered as extra colour channels, with a zero
background so that empty pixels carry no semantics."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

import raster
from gaussians.sh import sh_colors
from pipeline.stage import ArtifactView, StageError

# Which `raster.render` backend draws the field ("auto": gsplat on CUDA, else the C++ CPU tiles).
# Tests set "reference" (dense, exact, small scenes).
RENDER_BACKEND = "auto"


@dataclass
class Geometry:
    """Activated Gaussian geometry, what `raster.render` takes."""

    means: Tensor  # [N, 3]
    quats: Tensor  # [N, 4] wxyz, unit
    scales: Tensor  # [N, 3] exp(log_scales)
    opacities: Tensor  # [N] sigmoid(opacity_logits)

    @classmethod
    def from_raw(cls, means: Tensor, log_scales: Tensor, quats: Tensor, opacity_logits: Tensor) -> "Geometry":
        from gaussians.model import activate_opacities, activate_scales

        return cls(means, torch.nn.functional.normalize(quats, dim=-1), activate_scales(log_scales),
                   activate_opacities(opacity_logits))

    @classmethod
    def from_artifact(cls, a: ArtifactView) -> "Geometry":
        t = lambda n: torch.as_tensor(np.asarray(a[n][...], np.float32))  # noqa: E731
        return cls.from_raw(t("means"), t("log_scales"), t("quats"), t("opacity_logits"))

    def subset(self, keep: Tensor) -> "Geometry":  # keep: [N] bool
        return Geometry(self.means[keep], self.quats[keep], self.scales[keep], self.opacities[keep])


@dataclass
class Camera:
    viewmat: Tensor  # [4, 4] world-to-camera
    K: Tensor  # [3, 3] pixels, OpenCV centres
    width: int
    height: int

    @classmethod
    def from_ingest(cls, ingest: ArtifactView, view: int, downsample: int = 1) -> "Camera":
        """Camera of ingest view `view`; `downsample` s keeps every s-th pixel starting at 0, so a
        pixel centre (u, v) of the small image is (s*u, s*v) of the full one."""
        c2w = np.asarray(ingest["c2w"][view], np.float64)
        K = np.asarray(ingest["K"][view], np.float64).copy()
        W, H = int(ingest.attrs["width"]), int(ingest.attrs["height"])
        if downsample > 1:
            K[:2] /= downsample
            W, H = (W + downsample - 1) // downsample, (H + downsample - 1) // downsample
        return cls(torch.as_tensor(np.linalg.inv(c2w), dtype=torch.float32),
                   torch.as_tensor(K, dtype=torch.float32), W, H)

    @property
    def center(self) -> Tensor:  # [3] camera position in world
        R, t = self.viewmat[:3, :3], self.viewmat[:3, 3]
        return -R.T @ t


def render_channels(geom: Geometry, colors: Tensor,  # [N, C] any channels: rgb, latents, both
                    cam: Camera, background: Tensor | None = None,  # [C]
                    ) -> Tensor:  # [H, W, C]
    return raster.render(geom.means, geom.quats, geom.scales, geom.opacities, colors, cam.viewmat, cam.K,
                         cam.width, cam.height, background, backend=RENDER_BACKEND).image


def view_colors(sh: Tensor,  # [N, coeff, 3], coeff = (degree+1)^2
                means: Tensor,  # [N, 3]
                cam_center: Tensor,  # [3]
                ) -> Tensor:  # [N, 3]
    """The 3DGS colour of every Gaussian seen from `cam_center`, at the degree the SH array holds."""
    degree = int(round(math.sqrt(sh.shape[1]))) - 1
    return sh_colors(degree, sh, means, cam_center)


def render_rgb(geom: Geometry, sh: Tensor,  # [N, coeff, 3]
               cam: Camera, background: Tensor | None = None) -> Tensor:  # [H, W, 3] in [0, 1]
    bg = torch.zeros(3) if background is None else background
    return render_channels(geom, view_colors(sh, geom.means, cam.center), cam, bg).clamp(0, 1)


REPLAY_BUDGET = 2 * 2**30
"""Bytes of recorded pair weights a FrozenRenderer keeps over all its cameras (a camera past it is
composited by the kernels each time, the same bits); ECONSG_FIELD_REPLAY_MB overrides it (0: no
recording)."""

REPLAY_ENV = "ECONSG_FIELD_REPLAY_MB"


def default_replay_budget() -> int:
    """REPLAY_BUDGET, or ECONSG_FIELD_REPLAY_MB MiB when that is set; a value that is not a
    non-negative number is a StageError naming the variable."""
    text = os.environ.get(REPLAY_ENV, "").strip()
    if not text:
        return REPLAY_BUDGET
    try:
        mib = float(text)
    except ValueError:
        mib = -1.0
    if not mib >= 0 or math.isinf(mib):
        raise StageError(f"{REPLAY_ENV}: expected a non-negative number of MiB, got {text!r}")
    return int(mib * 2**20)


class FrozenRenderer:
    """`render_channels` for fixed geometry and background zero, many times over the same cameras:
    each camera's projection, depth order, visibility and tile binning are computed once and kept,
    and only the channels are rasterised (no depth channel), through the C++ rasteriser. Same pixels and same
    channel gradients as `render_channels` (the rasteriser treats every channel independently).
    With `replay` (the default) each camera's blending weights are recorded by its first step's
    kernels (`_ext._RecordTiles`, kept when its backward has run, up to `replay_budget` bytes in
    all, by default `default_replay_budget()`) and the channels of later steps are composited from
    them (`_ext._ReplayTiles`): the same bits again, without the exp and the row tests.
    Falls back to `render_channels` where that C++ path is not what `render_channels` would use
    (another RENDER_BACKEND, CUDA tensors, no extension)."""

    def __init__(self, geom: Geometry, replay: bool = True, replay_budget: int | None = None):
        self.geom = geom
        self._cache: dict[int, tuple] = {}
        self.replay = replay
        self.replay_budget = int(default_replay_budget() if replay_budget is None else replay_budget)
        self.recorded_bytes = 0
        self._budget_full = False  # a record did not fit: no more recording
        self._records: dict[int, tuple] = {}  # id(cam) -> (cam, record)

    def _direct(self) -> bool:
        if RENDER_BACKEND not in ("auto", "cpu") or self.geom.means.is_cuda:
            return False
        from raster import _ext

        return _ext.module() is not None

    def __call__(self, colors: Tensor, cam: Camera) -> Tensor:  # colors [N, C] -> [H, W, C]
        if not self._direct():
            return render_channels(self.geom, colors, cam)
        from raster import _ext
        from raster.project import project

        hit = self._cache.get(id(cam))
        if hit is None or hit[0] is not cam:
            g = self.geom
            with torch.no_grad():
                proj = project(g.means, g.quats, g.scales, cam.viewmat, cam.K, cam.width, cam.height)
                visible = torch.nonzero(proj.radii > 0).squeeze(1)
                order = visible[torch.argsort(proj.depths[visible], stable=True)].contiguous()
                hit = (cam, proj.means2d.float().contiguous(), proj.conics.float().contiguous(),
                       g.opacities.detach().float().contiguous(), proj.tile_rect.to(torch.int32).contiguous(), order)
                # the tile lists and reach boxes too: they depend only on the geometry and the camera
                hit = hit + (tuple(_ext.module().bin(*hit[1:], cam.width, cam.height)),)
            self._cache[id(cam)] = hit
        _, means2d, conics, opac, rect, order, binning = hit
        values = colors.float()
        if self.replay and colors.shape[1] <= _ext.REPLAY_MAX_CHANNELS:
            kept = self._records.get(id(cam))
            if kept is not None and kept[0] is cam:
                return _ext._ReplayTiles.apply(values, binning, kept[1], cam.width, cam.height)
            if not self._budget_full and self.recorded_bytes < self.replay_budget and values.requires_grad \
                    and torch.is_grad_enabled():
                # the first step of this view: the kernels, which also record the pair weights
                return _ext._RecordTiles.apply(values, means2d, conics, opac, binning, cam.width, cam.height,
                                               lambda record: self._keep(cam, record))
        out, _ = _ext._RasterizeTiles.apply(means2d, conics, opac, values, rect, order, cam.width, cam.height,
                                            binning)
        return out

    def _keep(self, cam: Camera, record: tuple) -> None:
        """Keeps a camera's record (from its first step's backward) if the budget has room."""
        from raster import _ext

        hit = self._records.get(id(cam))
        if hit is not None and hit[0] is cam:
            return  # already kept (the camera was rendered twice before a backward)
        size = _ext.record_bytes(record)
        if self.recorded_bytes + size > self.replay_budget:
            self._budget_full = True  # the views are alike in size: the next one would not fit either
            return
        self.recorded_bytes += size
        self._records[id(cam)] = (cam, record)

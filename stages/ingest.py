"""ingest: posed images in our conventions — the input of every later step.

Reads a dataset (or renders the synthetic room) into images, intrinsics, OpenCV camera-to-world
poses, metric depth (NaN unknown), per-pixel labels (-1 unlabelled), the class names, and the
split: every `test_every`-th view (0, k, 2k, ...) is a test view, held out of every later stage's
fitting. Dataset paths stay out of the cache key; the contents of the files read enter it
through `raw_inputs`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.stage import Context, Inputs, Outputs, StageError
from pipeline.config import between, non_negative, one_of
from readers import FILE_READERS, FORMATS, Scene
from readers.common import check_class_names, scaled_size, select_frames
from readers.synthetic import RoomOptions, generate

VERSION = 1
INPUTS: tuple[str, ...] = ()


@dataclass(frozen=True)
class Params:
    format: str = "synthetic"
    """Dataset format: synthetic (the built-in room), replica, scannet, colmap or transforms."""
    path: str = field(default="", metadata={"key": False})
    """Dataset folder (or, for transforms, the JSON file), relative to the project root."""
    downscale: int = 1
    """Divide the image width and height by this (intrinsics follow; depth and labels nearest)."""
    test_every: int = 8
    """Every k-th view (0, k, 2k, ...) is a test view; 0 holds none out."""
    max_views: int = 0
    """Keep at most this many views after frame_stride; 0 keeps all."""
    frame_stride: int = 1
    """Keep every n-th frame of the dataset."""
    white_background: bool = False
    """Composite RGBA images (Blender scenes) on white instead of black."""
    classes: tuple[str, ...] = ()
    """Vocabulary for a dataset without its own class list (e.g. COLMAP, Blender scenes)."""
    label_map: str = field(default="", metadata={"key": False})
    """ScanNet: path of scannetv2-labels.combined.tsv (found beside the scene when empty)."""
    label_set: str = "nyu40"
    """ScanNet: classes the raw labels map to, nyu40 or scannet20."""
    transforms_file: str = ""
    """transforms: file name inside path (default transforms.json, else transforms_train.json)."""
    synthetic: RoomOptions = RoomOptions()
    """The built-in room's own options (`readers/synthetic.py` RoomOptions: one help text per field
    there): `scene.synthetic.width`, `.seed`, `.layout`, ... (width and height before `downscale`)."""


def _check_format(params: Params) -> None:
    if params.format not in FORMATS:
        raise StageError(f"scene.format: unknown format {params.format!r}; expected one of {', '.join(FORMATS)}")


def raw_inputs(params: Params) -> list[Path]:
    """Every file ingest reads, so their contents (not their paths) enter the cache key."""
    _check_format(params)
    if params.format == "synthetic":
        return []
    return list(FILE_READERS[params.format].index(params.path, params).files)


def _synthetic(params: Params, ctx: Context) -> Scene:
    room = params.synthetic
    h, w = scaled_size(room.height, room.width, params.downscale)
    options = dataclasses.replace(room, width=w, height=h)
    views = select_frames(room.num_views, params) + list(range(room.num_views, room.num_views + room.novel_views))
    return generate(options, ctx.progress, views=views)


def split(num_views: int, test_every: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, test) view indices: views 0, k, 2k, ... are test views."""
    if test_every < 0:
        raise StageError(f"scene.test_every: expected 0 (no test views) or a positive step, got {test_every}")
    is_test = np.zeros(num_views, bool)
    if test_every:
        is_test[::test_every] = True
    train, test = np.flatnonzero(~is_test), np.flatnonzero(is_test)
    if len(train) == 0:
        raise StageError(f"scene.test_every: {test_every} leaves no training view among {num_views}; expected a larger step")
    return train.astype(np.int64), test.astype(np.int64)


def run(params: Params, inputs: Inputs, ctx: Context) -> Outputs:
    _check_format(params)
    if params.format == "synthetic":
        scene = _synthetic(params, ctx)
    else:
        reader = FILE_READERS[params.format]
        scene = reader.load(reader.index(params.path, params, ctx.log), params, ctx.progress)
    if params.classes and scene.labels is not None:
        raise StageError(f"scene.classes: {params.path} has its own labelled class list; expected scene.classes empty")
    if scene.labels is not None:
        check_class_names(scene.class_names, f"{params.path or params.format}: class list")
    n, h, w = scene.images.shape[:3]
    if params.format == "synthetic" and params.synthetic.novel_views > 0:
        test = np.arange(n - params.synthetic.novel_views, n, dtype=np.int64)
        train = np.arange(n - params.synthetic.novel_views, dtype=np.int64)
    else:
        train, test = split(n, params.test_every)

    out = Outputs()
    out.add("images", scene.images, ("view", "y", "x", "rgb"))
    out.add("K", scene.K.astype(np.float64), ("view", "row", "col"))
    out.add("c2w", scene.c2w.astype(np.float64), ("view", "row", "col"))
    depth = scene.depth if scene.depth is not None else np.full((n, h, w), np.nan, np.float32)
    labels = scene.labels if scene.labels is not None else np.full((n, h, w), -1, np.int16)
    out.add("depth", depth.astype(np.float32), ("view", "y", "x"))
    out.add("labels", labels.astype(np.int16), ("view", "y", "x"), ground_truth=True)
    out.add("class_names", np.array(scene.class_names, dtype=str), ("class",))
    out.add("train", train, ("train_view",))
    out.add("test", test, ("test_view",))
    out.attrs.update({
        "format": params.format,
        "has_depth": bool(scene.depth is not None and np.isfinite(scene.depth).any()),
        "has_labels": bool(scene.labels is not None and (scene.labels >= 0).any()),
        "width": int(w), "height": int(h), "num_views": int(n),
        "background": scene.background,
    })
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {
    "format": one_of(*FORMATS),
    "downscale": between(1), "test_every": non_negative(), "max_views": non_negative(),
    "frame_stride": between(1),
}  # the room's own fields: readers/synthetic.py RoomOptions.RANGES

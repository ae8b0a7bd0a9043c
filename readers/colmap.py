"""A COLMAP project: `images/` and a sparse model in `sparse/0` (or `sparse/`), binary or text.

Registered images are read in name order. COLMAP stores world-to-camera poses in OpenCV axes and
puts pixel centres at +0.5: the principal point is shifted by -0.5 into ours. Radial / OpenCV
distortion is removed with OpenCV so every view is a pinhole camera. There is no depth (NaN).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.stage import StageError
from readers.common import (Log, Progress, ReadOptions, Scene, SceneIndex, check_rigid, intrinsics, load_frames,
                            no_progress, read_image, require_dir, select_frames)

MODEL_FILES = ("cameras", "images", "points3D")
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
DISTORTED_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV")


def model_dir(root: Path) -> Path:
    for cand in (root / "sparse" / "0", root / "sparse"):
        if all((cand / f"{name}.bin").is_file() for name in MODEL_FILES) or \
                all((cand / f"{name}.txt").is_file() for name in MODEL_FILES):
            return cand
    raise StageError(f"{root / 'sparse' / '0'}: no COLMAP model; expected cameras, images and points3D as .bin or .txt")


def _pose(image: Any) -> np.ndarray:
    """world-to-camera 3x4 of a pycolmap image, across pycolmap versions (property or method)."""
    rig = image.cam_from_world
    rig = rig() if callable(rig) else rig
    return np.asarray(rig.matrix(), dtype=np.float64)


def camera_K_dist(camera: Any, where: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Our K (pixel centres at integers) and OpenCV distortion coefficients, or None."""
    model = camera.model_name if hasattr(camera, "model_name") else str(camera.model).split(".")[-1]
    p = [float(v) for v in camera.params]
    if model == "SIMPLE_PINHOLE":
        f, cx, cy = p
        return intrinsics(f, f, cx - 0.5, cy - 0.5), None
    if model == "PINHOLE":
        fx, fy, cx, cy = p
        return intrinsics(fx, fy, cx - 0.5, cy - 0.5), None
    if model == "SIMPLE_RADIAL":
        f, cx, cy, k = p
        return intrinsics(f, f, cx - 0.5, cy - 0.5), np.array([k, 0, 0, 0], float)
    if model == "RADIAL":
        f, cx, cy, k1, k2 = p
        return intrinsics(f, f, cx - 0.5, cy - 0.5), np.array([k1, k2, 0, 0], float)
    if model == "OPENCV":
        fx, fy, cx, cy, k1, k2, p1, p2 = p
        return intrinsics(fx, fy, cx - 0.5, cy - 0.5), np.array([k1, k2, p1, p2], float)
    raise StageError(f"{where}: camera model {model} not supported; expected one of "
                     f"{', '.join(PINHOLE_MODELS + DISTORTED_MODELS)} (undistort with colmap image_undistorter)")


def index(path: str | Path, options: Any = ReadOptions(), log: Log = lambda m: None) -> SceneIndex:
    root = require_dir(path)
    images_dir = root / "images"
    if not images_dir.is_dir():
        raise StageError(f"{images_dir}: missing; expected the folder of the images the COLMAP model names")
    sparse = model_dir(root)
    try:
        import pycolmap  # here, not at import: cached runs never need it

        rec = pycolmap.Reconstruction(str(sparse))
    except Exception as e:  # pycolmap raises its own error types for a corrupt model
        raise StageError(f"{sparse}: unreadable COLMAP model ({e})") from None
    registered = sorted((img for img in rec.images.values() if getattr(img, "has_pose", True)), key=lambda i: i.name)
    if not registered:
        raise StageError(f"{sparse}: the model has no registered images")
    frames = []
    for img in registered:
        w2c = np.eye(4)
        w2c[:3] = _pose(img)
        where = f"{sparse}: image {img.name}"
        c2w = check_rigid(np.linalg.inv(check_rigid(w2c, where)), where)
        K, dist = camera_K_dist(rec.cameras[img.camera_id], f"{sparse}: camera {img.camera_id}")
        frames.append({"name": img.name, "image": images_dir / img.name, "c2w": c2w, "K": K, "dist": dist})
    frames = [frames[i] for i in select_frames(len(frames), options)]
    model_files = sorted(p for p in sparse.iterdir() if p.stem in MODEL_FILES)
    return SceneIndex(root, frames, model_files + [f["image"] for f in frames], {"model": sparse})


def load(idx: SceneIndex, options: Any = ReadOptions(), progress: Progress = no_progress) -> Scene:
    import cv2

    def read_frame(fr: dict) -> dict:
        image, _ = read_image(fr["image"])
        if fr["dist"] is not None and np.any(fr["dist"] != 0):
            image = cv2.undistort(image, fr["K"], fr["dist"])
        return {"name": fr["name"], "image": image, "K": fr["K"]}

    arrays = load_frames(idx, options, progress, read_frame, "read colmap")
    return Scene(images=arrays["images"], K=arrays["K"], c2w=np.stack([f["c2w"] for f in idx.frames]),
                 class_names=list(getattr(options, "classes", ())), frame_names=[f["name"] for f in idx.frames])

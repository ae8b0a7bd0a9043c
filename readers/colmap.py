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
    counts = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8}
    if model in counts and len(p) != counts[model]:
        raise StageError(f"{where}: {model} camera has {len(p)} params, expected {counts[model]}")
    if not np.all(np.isfinite(p)):
        raise StageError(f"{where}: camera params {p} are not all finite")
    size = (int(getattr(camera, "width", 1)), int(getattr(camera, "height", 1)))
    if min(size) < 1:
        raise StageError(f"{where}: camera size {size[0]}x{size[1]}; expected a positive width and height")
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


def check_text_images(path: Path) -> None:
    """images.txt line by line: pycolmap takes a zero quaternion (no rotation at all) for some pose,
    so each image line must have ten fields and a finite quaternion of non-zero norm."""
    try:
        lines = path.read_bytes().decode("utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise StageError(f"{path}: unreadable or not UTF-8 text ({e})") from None
    expect_image = True  # an image line, then its (possibly empty) line of 2D points
    for n, line in enumerate(lines, 1):
        if line.startswith("#") or (expect_image and not line.strip()):
            continue
        if expect_image:
            fields = line.split()
            if len(fields) < 10:
                raise StageError(f"{path}:{n}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, "
                                 f"found {len(fields)} fields")
            try:
                q = np.array([float(v) for v in fields[1:8]])
            except ValueError:
                raise StageError(f"{path}:{n}: pose fields are not numbers ({' '.join(fields[1:8])})") from None
            if not np.all(np.isfinite(q)) or np.linalg.norm(q[:4]) < 1e-9:
                raise StageError(f"{path}:{n}: expected a finite, non-zero quaternion and a finite translation, "
                                 f"got {' '.join(fields[1:8])}")
        expect_image = not expect_image


def index(path: str | Path, options: Any = ReadOptions(), log: Log = lambda m: None) -> SceneIndex:
    root = require_dir(path)
    images_dir = root / "images"
    if not images_dir.is_dir():
        raise StageError(f"{images_dir}: missing; expected the folder of the images the COLMAP model names")
    sparse = model_dir(root)
    if (sparse / "images.txt").is_file() and not (sparse / "images.bin").is_file():
        check_text_images(sparse / "images.txt")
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
        if img.camera_id not in rec.cameras:
            raise StageError(f"{where}: names camera {img.camera_id}, which the model lacks")
        camera = rec.cameras[img.camera_id]
        K, dist = camera_K_dist(camera, f"{sparse}: camera {img.camera_id}")
        frames.append({"name": img.name, "image": images_dir / img.name, "c2w": c2w, "K": K, "dist": dist,
                       "where": where, "size": (int(camera.height), int(camera.width))})
    frames = [frames[i] for i in select_frames(len(frames), options)]
    model_files = sorted(p for p in sparse.iterdir() if p.stem in MODEL_FILES)
    return SceneIndex(root, frames, model_files + [f["image"] for f in frames], {"model": sparse})


def load(idx: SceneIndex, options: Any = ReadOptions(), progress: Progress = no_progress) -> Scene:
    import cv2

    def read_frame(fr: dict) -> dict:
        image, _ = read_image(fr["image"])
        if image.shape[:2] != fr["size"]:
            raise StageError(f"{fr['image']}: image is {image.shape[1]}x{image.shape[0]}, expected "
                             f"{fr['size'][1]}x{fr['size'][0]} as its COLMAP camera says")
        if fr["dist"] is not None and np.any(fr["dist"] != 0):
            image = cv2.undistort(image, fr["K"], fr["dist"])
        return {"name": fr["name"], "image": image, "K": fr["K"]}

    arrays = load_frames(idx, options, progress, read_frame, "read colmap")
    return Scene(images=arrays["images"], K=arrays["K"], c2w=np.stack([f["c2w"] for f in idx.frames]),
                 class_names=list(getattr(options, "classes", ())), frame_names=[f["name"] for f in idx.frames])

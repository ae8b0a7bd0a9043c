"""nerfstudio / instant-ngp / Blender `transforms.json`.

Cameras are OpenGL camera-to-world (x right, y up, looking down -z) and are turned into OpenCV
ones. Intrinsics are `fl_x`, `fl_y`, `cx`, `cy`, `w`, `h` (top level or per frame), or Blender's
`camera_angle_x` with the size taken from the image. An explicit `cx`/`cy` follows COLMAP's
pixel-centre-at-+0.5 convention (nerfstudio and instant-ngp write them from COLMAP) and is
shifted by -0.5; a Blender camera's principal point is the image centre, (W - 1) / 2 in ours.

Per frame, optionally: `depth_file_path` (metres = value * top-level `depth_scale`, 0 unknown)
and, our extension, `semantic_file_path` (a PNG of indices into the top-level `semantic_classes`;
the index `semantic_ignore_index`, when given, means unlabelled and its name is dropped).
A frame whose image file is missing is skipped with a warning. Blender's `file_path` entries
lack the `.png` suffix; it is tried when the bare name does not exist.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.stage import StageError
from readers.common import (Log, Progress, ReadOptions, Scene, SceneIndex, check_class_names, check_rigid,
                            intrinsics, load_frames, matrix, no_progress, number, opengl_to_opencv, read_image,
                            read_json, read_single_channel, require_file, select_frames)

DEFAULT_NAMES = ("transforms.json", "transforms_train.json")
"""Looked for, in this order, when scene.path is a folder and scene.transforms_file is empty."""

_SUFFIXES = ("", ".png", ".jpg", ".jpeg", ".exr")


def transforms_path(path: str | Path, transforms_file: str = "") -> Path:
    p = Path(path)
    if not str(path):
        raise StageError("scene.path: expected the folder holding transforms.json (or the file), got an empty string")
    if not p.exists():
        raise StageError(f"scene.path: data path {p} does not exist")
    if p.is_file():
        return p
    if transforms_file:
        return require_file(p / transforms_file, "the transforms JSON named by scene.transforms_file")
    for name in DEFAULT_NAMES:
        if (p / name).is_file():
            return p / name
    raise StageError(f"{p}: no {' or '.join(DEFAULT_NAMES)} found; expected a nerfstudio / Blender transforms file")


def _resolve(base: Path, rel: str) -> Path | None:
    for suffix in _SUFFIXES:
        cand = base / (rel + suffix)
        if cand.is_file():
            return cand
    return None


def index(path: str | Path, options: Any = ReadOptions(), log: Log = lambda m: None) -> SceneIndex:
    json_path = transforms_path(path, getattr(options, "transforms_file", ""))
    meta = read_json(json_path, "a nerfstudio / Blender transforms file")
    if not isinstance(meta, dict):
        raise StageError(f"{json_path}: expected a JSON object with a 'frames' list, got {type(meta).__name__}")
    if not isinstance(meta.get("frames"), list) or not meta["frames"]:
        raise StageError(f"{json_path}: expected a non-empty 'frames' list")
    base = json_path.parent
    frames = []
    for n, fr in enumerate(meta["frames"]):
        where = f"{json_path}: frames[{n}]"
        if not isinstance(fr, dict):
            raise StageError(f"{where}: expected an object with 'file_path' and 'transform_matrix', got {type(fr).__name__}")
        if "file_path" not in fr or "transform_matrix" not in fr:
            raise StageError(f"{where}: expected keys 'file_path' and 'transform_matrix'")
        for key in ("file_path", "depth_file_path", "semantic_file_path"):
            if key in fr and (not isinstance(fr[key], str) or not fr[key] or "\0" in fr[key]):
                raise StageError(f"{where}.{key}: expected a relative file path (a string), got {fr[key]!r}")
        image = _resolve(base, fr["file_path"])
        if image is None:
            log(f"warning: {where}: image {base / fr['file_path']} missing, frame skipped")
            continue
        c2w_gl = check_rigid(matrix(fr["transform_matrix"], (4, 4), f"{where}.transform_matrix"),
                             f"{where}.transform_matrix")
        entry = {"name": str(fr["file_path"]), "image": image, "c2w": opengl_to_opencv(c2w_gl), "meta": fr,
                 "where": where}
        for key in ("depth_file_path", "semantic_file_path"):
            if key in fr:
                p = _resolve(base, fr[key])
                if p is None:
                    raise StageError(f"{where}.{key}: file {base / fr[key]} missing")
                entry[key] = p
        frames.append(entry)
    if not frames:
        raise StageError(f"{json_path}: none of the {len(meta['frames'])} frames has its image file")
    for key in ("depth_file_path", "semantic_file_path"):
        have = sum(key in f for f in frames)
        if 0 < have < len(frames):
            missing = next(f["where"] for f in frames if key not in f)
            raise StageError(f"{missing}: has no {key} while {have} of {len(frames)} frames do; expected it on every frame")
    semantic = "semantic_file_path" in frames[0]
    if semantic:
        names = meta.get("semantic_classes")
        if not isinstance(names, list):
            raise StageError(f"{json_path}: semantic_file_path given but no 'semantic_classes' list")
        bad = next((i for i, c in enumerate(names) if not isinstance(c, str)), None)
        if bad is not None:
            raise StageError(f"{json_path}: semantic_classes[{bad}]: expected a class name (a string), got {names[bad]!r}")
        check_class_names(names, f"{json_path}: semantic_classes")
        ignore = meta.get("semantic_ignore_index")
        if ignore is not None:
            number(ignore, f"{json_path}: semantic_ignore_index", integer=True)
    for key in ("depth_scale", "depth_unit_scale_factor"):
        if key in meta and "depth_file_path" in frames[0]:
            number(meta[key], f"{json_path}: {key} (metres per depth unit)", positive=True)
    keep = select_frames(len(frames), options)
    frames = [frames[i] for i in keep]
    files = [json_path] + [f[k] for f in frames for k in ("image", "depth_file_path", "semantic_file_path") if k in f]
    return SceneIndex(base, frames, files, {"json": meta, "json_path": json_path})


def _K(meta: dict, fr: dict, hw: tuple[int, int], where: str) -> np.ndarray:
    """Intrinsics in our pixel-centre convention; per-frame keys override the top level."""
    get = lambda k: fr.get(k, meta.get(k))  # noqa: E731
    field = lambda k: f"{where}.{k}" if k in fr else f"{where} (top-level {k})"  # noqa: E731
    h, w = hw
    size = {k: number(get(k), field(k), positive=True, integer=True) for k in ("w", "h") if get(k) is not None}
    if len(size) == 2 and (size["h"], size["w"]) != (h, w):
        raise StageError(f"{where}: image is {w}x{h}, expected {size['w']}x{size['h']} as 'w'/'h' say")
    if get("fl_x") is not None:
        fx = number(get("fl_x"), field("fl_x"), positive=True)
        fy = number(get("fl_y"), field("fl_y"), positive=True) if get("fl_y") is not None else fx
        cx = number(get("cx"), field("cx")) - 0.5 if get("cx") is not None else (w - 1) / 2
        cy = number(get("cy"), field("cy")) - 0.5 if get("cy") is not None else (h - 1) / 2
        return intrinsics(fx, fy, cx, cy)
    if get("camera_angle_x") is not None:
        def angle(k: str) -> float:
            a = number(get(k), field(k), positive=True)
            if not a < math.pi:
                raise StageError(f"{field(k)}: field of view {a} radians; expected one in (0, pi)")
            return a

        fx = 0.5 * w / math.tan(0.5 * angle("camera_angle_x"))
        fy = 0.5 * h / math.tan(0.5 * angle("camera_angle_y")) if get("camera_angle_y") is not None else fx
        return intrinsics(fx, fy, (w - 1) / 2, (h - 1) / 2)
    raise StageError(f"{where}: no intrinsics; expected 'fl_x' (with fl_y, cx, cy) or 'camera_angle_x'")


def _distortion(meta: dict, fr: dict, where: str) -> np.ndarray | None:
    """OpenCV coefficients (k1, k2, p1, p2, k3) of a nerfstudio OPENCV camera, None when zero."""
    model = fr.get("camera_model", meta.get("camera_model", "OPENCV"))
    if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE"):
        raise StageError(f"{where}: camera_model {model} not supported; expected OPENCV or PINHOLE")
    value = lambda k: fr.get(k, meta.get(k))  # noqa: E731
    coeffs = np.array([0.0 if value(k) is None else number(value(k), f"{where}.{k}")
                       for k in ("k1", "k2", "p1", "p2", "k3")])
    return coeffs if np.any(coeffs != 0) else None


def load(idx: SceneIndex, options: Any = ReadOptions(), progress: Progress = no_progress) -> Scene:
    import cv2

    meta, json_path = idx.meta["json"], idx.meta["json_path"]
    white = bool(getattr(options, "white_background", False))
    had_alpha = []
    depth_scale = None
    if "depth_file_path" in idx.frames[0]:
        depth_scale = number(meta.get("depth_scale", meta.get("depth_unit_scale_factor", 1e-3)),
                             f"{json_path}: depth_scale (metres per depth unit)", positive=True)
    names: list[str] = []
    lut = None
    if "semantic_file_path" in idx.frames[0]:
        classes = [str(c) for c in meta["semantic_classes"]]
        ignore = meta.get("semantic_ignore_index")
        ignore = None if ignore is None else int(ignore)
        # drop the ignore entry from the names and renumber the classes after it
        names = [c for i, c in enumerate(classes) if i != ignore]
        check_class_names(names, f"{json_path}: semantic_classes (without the ignore index)")
        lut = np.full(65536, -2, np.int16)  # -2 marks a value outside the class list
        for i in range(len(classes)):
            lut[i] = -1 if i == ignore else i - (1 if ignore is not None and 0 <= ignore < i else 0)
        if ignore is not None and 0 <= int(ignore) < 65536:
            lut[int(ignore)] = -1
    else:
        names = list(getattr(options, "classes", ()))

    def read_frame(fr: dict) -> dict:
        image, alpha = read_image(fr["image"], white)
        had_alpha.append(alpha)
        K = _K(meta, fr["meta"], image.shape[:2], fr["where"])
        dist = _distortion(meta, fr["meta"], fr["where"])
        if dist is not None:
            image = cv2.undistort(image, K, dist)
        out = {"name": fr["name"], "image": image, "K": K}
        if "depth_file_path" in fr:
            raw = read_single_channel(fr["depth_file_path"], "a depth image").astype(np.float32)
            out["depth"] = np.where(raw > 0, raw * depth_scale, np.nan).astype(np.float32)
        if lut is not None:
            raw = read_single_channel(fr["semantic_file_path"], "a PNG of class indices").astype(np.int64)
            labels = lut[raw.clip(0, 65535)]
            if (labels == -2).any():
                bad = int(raw[labels == -2].max())
                raise StageError(f"{fr['semantic_file_path']}: class index {bad} outside semantic_classes "
                                 f"(0..{len(meta['semantic_classes']) - 1})")
            out["labels"] = labels
        return out

    arrays = load_frames(idx, options, progress, read_frame, "read transforms")
    background = ([1.0, 1.0, 1.0] if white else [0.0, 0.0, 0.0]) if any(had_alpha) else None
    return Scene(images=arrays["images"], K=arrays["K"], c2w=np.stack([f["c2w"] for f in idx.frames]),
                 depth=arrays.get("depth"), labels=arrays.get("labels"), class_names=names, background=background,
                 frame_names=[f["name"] for f in idx.frames])

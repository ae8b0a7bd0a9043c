"""Replica in the NICE-SLAM layout, with optional Semantic-NeRF labels.

    <scene>/results/frameNNNNNN.jpg     colour
    <scene>/results/depthNNNNNN.png     uint16, metres = value / scale
    <scene>/traj.txt                    one row-major camera-to-world 4x4 per line (OpenCV axes)
    <scene>/cam_params.json             {"camera": {w, h, fx, fy, cx, cy, scale}} (here or one up)
    <scene>/semantic_class/semantic_class_N.png   optional: Replica class id per pixel, 0 unlabelled
    <scene>/info_semantic.json          optional: Replica's class list (id -> name), here or one up
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.stage import StageError
from readers.common import (Log, Progress, ReadOptions, Scene, SceneIndex, check_class_names, check_counts,
                            check_rigid, intrinsics, load_frames, no_progress, number, read_image, read_json,
                            read_single_channel, read_text, require_dir, select_frames)


def _numbered(folder: Path, pattern: str) -> list[Path]:
    """Files of folder whose name matches pattern (one integer group), in numeric order."""
    if not folder.is_dir():
        return []
    rx = re.compile(pattern)
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := rx.fullmatch(p.name))]
    return [p for _, p in sorted(found)]


def _find_up(root: Path, name: str) -> Path | None:
    for folder in (root, root.parent):
        if (folder / name).is_file():
            return folder / name
    return None


def read_poses(path: Path) -> list[np.ndarray]:
    """traj.txt: one camera-to-world 4x4 per non-empty line, row-major."""
    poses = []
    for lineno, line in enumerate(read_text(path, "camera-to-world poses, 16 numbers a line").splitlines(), 1):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            raise StageError(f"{path}:{lineno}: expected 16 numbers, found non-numeric text") from None
        if len(values) != 16:
            raise StageError(f"{path}:{lineno}: expected 16 numbers (a row-major 4x4), found {len(values)}")
        poses.append(check_rigid(np.array(values).reshape(4, 4), f"{path}:{lineno}"))
    return poses


def read_camera(path: Path) -> dict[str, float]:
    """cam_params.json: fx, fy (positive), cx, cy (finite), optional w, h (positive integers) and
    depth `scale` (positive units per metre)."""
    cam = read_json(path, "the camera intrinsics {\"camera\": {w, h, fx, fy, cx, cy, scale}}")
    if isinstance(cam, dict) and "camera" in cam:
        cam = cam["camera"]
        where = f"{path}: camera"
    else:
        where = f"{path}:"
    if not isinstance(cam, dict):
        raise StageError(f"{where} expected an object of w, h, fx, fy, cx, cy and scale, got {type(cam).__name__}")
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in cam]
    if missing:
        raise StageError(f"{path}: missing camera keys {missing}; expected w, h, fx, fy, cx, cy and depth scale")
    out = {k: number(cam[k], f"{where}.{k}".replace(":.", ": "), positive=k in ("fx", "fy")) for k in ("fx", "fy", "cx", "cy")}
    for k in ("w", "h"):
        if k in cam:
            out[k] = number(cam[k], f"{where}.{k}".replace(":.", ": "), positive=True, integer=True)
    if "scale" in cam:
        out["scale"] = number(cam["scale"], f"{where}.scale (depth units per metre)".replace(":.", ": "), positive=True)
    return out


def replica_classes(path: Path) -> tuple[list[str], dict[int, int]]:
    """Class names (Replica's hyphens made spaces, so a text encoder reads words) and the map from
    Replica class id to index in that list."""
    info = read_json(path, "Replica's class list {\"classes\": [{\"id\": N, \"name\": ...}]}")
    classes = info.get("classes", []) if isinstance(info, dict) else None
    if not isinstance(classes, list):
        raise StageError(f"{path}: expected an object with a 'classes' list of {{id, name}}")
    ids = set()
    for n, c in enumerate(classes):
        if not isinstance(c, dict) or "id" not in c or not isinstance(c.get("name"), str):
            raise StageError(f"{path}: classes[{n}]: expected {{\"id\": integer, \"name\": string}}, got {c!r}")
        cid = number(c["id"], f"{path}: classes[{n}].id", integer=True)
        if cid in ids:
            raise StageError(f"{path}: classes[{n}].id: {cid} appears twice; expected unique class ids")
        ids.add(cid)
    classes = sorted(classes, key=lambda c: int(c["id"]))
    names = check_class_names([str(c["name"]).replace("-", " ") for c in classes], f"{path}: classes")
    return names, {int(c["id"]): i for i, c in enumerate(classes)}


def index(path: str | Path, options: Any = ReadOptions(), log: Log = lambda m: None) -> SceneIndex:
    root = require_dir(path)
    results = root / "results"
    if not results.is_dir():
        raise StageError(f"{results}: missing; expected the NICE-SLAM folder of frameNNNNNN.jpg / depthNNNNNN.png")
    images = _numbered(results, r"frame(\d+)\.(?:jpg|png)")
    if not images:
        raise StageError(f"{results}: no frameNNNNNN.jpg images found")
    depths = _numbered(results, r"depth(\d+)\.png")
    traj = root / "traj.txt"
    poses = read_poses(traj)
    labels = _numbered(root / "semantic_class", r"semantic_class_(\d+)\.png")
    counts = {"images": len(images), f"poses in {traj.name}": len(poses)}
    if depths:
        counts["depth"] = len(depths)
    if labels:
        counts["semantic_class"] = len(labels)
    check_counts(root, counts)
    cam_path = _find_up(root, "cam_params.json")
    if cam_path is None:
        raise StageError(f"{root / 'cam_params.json'}: missing; expected the camera intrinsics and depth scale")
    cam = read_camera(cam_path)
    info = _find_up(root, "info_semantic.json")
    if labels and info is None:
        raise StageError(f"{root / 'info_semantic.json'}: missing; expected Replica's class list for semantic_class/")
    keep = select_frames(len(images), options)
    frames = [{"name": images[i].name, "image": images[i], "pose": poses[i],
               "depth": depths[i] if depths else None, "labels": labels[i] if labels else None} for i in keep]
    files = [traj, cam_path] + ([info] if info else [])
    for f in frames:
        files += [p for p in (f["image"], f["depth"], f["labels"]) if p is not None]
    return SceneIndex(root, frames, files, {"camera": cam, "cam_path": cam_path, "info": info})


def load(idx: SceneIndex, options: Any = ReadOptions(), progress: Progress = no_progress) -> Scene:
    cam = idx.meta["camera"]
    scale = cam.get("scale", 6553.5)
    if scale <= 0:
        raise StageError(f"{idx.meta['cam_path']}: depth scale {scale}; expected a positive number of units per metre")
    K = intrinsics(cam["fx"], cam["fy"], cam["cx"], cam["cy"])
    names, id_to_index = replica_classes(idx.meta["info"]) if idx.meta["info"] else (list(options.classes), {})
    lut = np.full(65536, -1, np.int16)
    for rid, i in id_to_index.items():
        if 0 < rid < 65536:  # id 0 is Replica's "unlabelled"
            lut[rid] = i

    def read_frame(fr: dict) -> dict:
        image, _ = read_image(fr["image"])
        out = {"name": fr["name"], "image": image, "K": K}
        if "w" in cam and "h" in cam and image.shape[:2] != (int(cam["h"]), int(cam["w"])):
            raise StageError(f"{fr['image']}: image is {image.shape[1]}x{image.shape[0]}, expected "
                             f"{int(cam['w'])}x{int(cam['h'])} from {idx.meta['cam_path'].name}")
        if fr["depth"] is not None:
            raw = read_single_channel(fr["depth"], "a uint16 depth PNG").astype(np.float32)
            out["depth"] = np.where(raw > 0, raw / scale, np.nan).astype(np.float32)
        if fr["labels"] is not None:
            raw = read_single_channel(fr["labels"], "a PNG of Replica class ids")
            out["labels"] = lut[raw.astype(np.int64).clip(0, 65535)]
        return out

    arrays = load_frames(idx, options, progress, read_frame, "read replica")
    return Scene(images=arrays["images"], K=arrays["K"], c2w=np.stack([f["pose"] for f in idx.frames]),
                 depth=arrays.get("depth"), labels=arrays.get("labels"), class_names=names,
                 frame_names=[f["name"] for f in idx.frames])

"""ScanNet exported frames (the layout of ScanNet's SensReader export).

    <scene>/color/N.jpg                 colour (e.g. 1296x968)
    <scene>/depth/N.png                 uint16 millimetres, 0 unknown (e.g. 640x480)
    <scene>/pose/N.txt                  camera-to-world 4x4 (OpenCV axes); invalid poses are -inf
    <scene>/intrinsic/intrinsic_color.txt, intrinsic_depth.txt   4x4 (the first 3x3 is K)
    <scene>/label-filt/N.png            optional: ScanNet raw category ids, 0 unlabelled

Depth is registered to colour by ScanNet's export but stored at its own size: it is resized to
the (downscaled) colour size with nearest sampling, so colour intrinsics apply to it. Labels are
mapped through `scannetv2-labels.combined.tsv` (scene.label_map, or found beside the scene) to
NYU40 classes (`label_set: nyu40`) or the 20 ScanNet benchmark classes (`label_set: scannet20`).
ScanNet marks frames its tracker lost with -inf poses: those are skipped with a warning.
"""

from __future__ import annotations

import csv
import re
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.stage import StageError
from readers.common import (Log, Progress, ReadOptions, Scene, SceneIndex, check_counts, check_intrinsics, check_rigid,
                            load_frames, no_progress, read_image, read_single_channel, read_text, require_dir,
                            require_file, select_frames)

SCANNET20_NYU40 = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)
"""NYU40 ids of the 20 ScanNet benchmark classes (those OpenScene evaluates)."""

LABEL_SETS = ("nyu40", "scannet20")
LABEL_MAP_NAME = "scannetv2-labels.combined.tsv"


def _numbered(folder: Path, suffix: str) -> dict[int, Path]:
    if not folder.is_dir():
        return {}
    rx = re.compile(r"(\d+)" + re.escape(suffix))
    return {int(m.group(1)): p for p in folder.iterdir() if (m := rx.fullmatch(p.name))}


def read_matrix(path: Path, what: str) -> np.ndarray:
    text = read_text(path, what)
    try:
        rows = [[float(v) for v in line.split()] for line in text.splitlines() if line.strip()]
        m = np.array(rows, dtype=np.float64)
    except ValueError:
        raise StageError(f"{path}: expected {what}, found non-numeric text or rows of unequal length") from None
    if m.shape != (4, 4):
        raise StageError(f"{path}: expected {what} as a 4x4 matrix, got shape {m.shape}")
    return m


def find_label_map(root: Path, option: str) -> Path:
    if option:
        return require_file(Path(option), "the ScanNet label map (scannetv2-labels.combined.tsv) named by scene.label_map")
    for folder in (root, root.parent, root.parent.parent, root.parent / "meta", root.parent.parent / "meta"):
        if (folder / LABEL_MAP_NAME).is_file():
            return folder / LABEL_MAP_NAME
    raise StageError(f"scene.label_map: {root}/label-filt needs the ScanNet label map {LABEL_MAP_NAME}; "
                     "none found beside the scene, expected its path in scene.label_map")


def label_lut(tsv: Path, label_set: str) -> tuple[list[str], np.ndarray]:
    """Class names and a look-up table from ScanNet raw id to class index (-1 unlabelled)."""
    if label_set not in LABEL_SETS:
        raise StageError(f"scene.label_set: {label_set!r} unknown; expected one of {', '.join(LABEL_SETS)}")
    nyu_names: dict[int, str] = {}
    raw_to_nyu: dict[int, int] = {}
    text = read_text(tsv, "the ScanNet label map (tab-separated, columns id and nyu40id)")
    reader = csv.DictReader(text.splitlines(), delimiter="\t")
    for lineno, row in enumerate(reader, 2):
        try:
            raw, nyu = int(row["id"]), int(row["nyu40id"])
        except (KeyError, ValueError, TypeError):
            raise StageError(f"{tsv}:{lineno}: expected integer columns 'id' and 'nyu40id'") from None
        raw_to_nyu[raw] = nyu
        if nyu > 0:
            nyu_names.setdefault(nyu, str(row.get("nyu40class") or f"class {nyu}"))
    ids = list(range(1, 41)) if label_set == "nyu40" else list(SCANNET20_NYU40)
    names = [nyu_names.get(i, f"class {i}") for i in ids]
    nyu_to_index = {nyu: k for k, nyu in enumerate(ids)}
    lut = np.full(65536, -1, np.int16)
    for raw, nyu in raw_to_nyu.items():
        if 0 < raw < 65536 and nyu in nyu_to_index:
            lut[raw] = nyu_to_index[nyu]
    return names, lut


def index(path: str | Path, options: Any = ReadOptions(), log: Log = lambda m: None) -> SceneIndex:
    root = require_dir(path)
    colors = _numbered(root / "color", ".jpg") or _numbered(root / "color", ".png")
    if not colors:
        raise StageError(f"{root / 'color'}: no N.jpg colour frames found")
    depths = _numbered(root / "depth", ".png")
    poses = _numbered(root / "pose", ".txt")
    labels = _numbered(root / "label-filt", ".png")
    counts = {"color": len(colors), "pose": len(poses)}
    if depths:
        counts["depth"] = len(depths)
    if labels:
        counts["label-filt"] = len(labels)
    check_counts(root, counts)
    for name, group in (("pose", poses), ("depth", depths), ("label-filt", labels)):
        if group and set(group) != set(colors):
            odd = sorted(set(group) ^ set(colors))[0]
            raise StageError(f"{root / name}: frame numbers differ from color/ (first: {odd}); expected one file per colour frame")
    K_path = root / "intrinsic" / "intrinsic_color.txt"
    K = check_intrinsics(read_matrix(K_path, "the colour intrinsics")[:3, :3], str(K_path))
    frames = []
    for n in sorted(colors):
        m = read_matrix(poses[n], "a camera-to-world pose")
        if not np.all(np.isfinite(m)):
            log(f"warning: {poses[n]}: invalid (non-finite) pose, frame {n} skipped")
            continue
        frames.append({"name": colors[n].name, "image": colors[n], "pose": check_rigid(m, str(poses[n])),
                       "depth": depths.get(n), "labels": labels.get(n), "pose_file": poses[n]})
    if not frames:
        raise StageError(f"{root / 'pose'}: every pose is invalid; expected finite camera-to-world matrices")
    frames = [frames[i] for i in select_frames(len(frames), options)]
    files = [K_path] + [p for f in frames for p in (f["image"], f["depth"], f["labels"], f["pose_file"]) if p]
    label_map = find_label_map(root, getattr(options, "label_map", "")) if labels else None
    if label_map:
        files.append(label_map)
    return SceneIndex(root, frames, files, {"K": K, "label_map": label_map})


def load(idx: SceneIndex, options: Any = ReadOptions(), progress: Progress = no_progress) -> Scene:
    K = idx.meta["K"]
    names, lut = (label_lut(idx.meta["label_map"], getattr(options, "label_set", "nyu40"))
                  if idx.meta["label_map"] else (list(getattr(options, "classes", ())), None))

    def read_frame(fr: dict) -> dict:
        image, _ = read_image(fr["image"])
        out = {"name": fr["name"], "image": image, "K": K}
        if fr["depth"] is not None:
            raw = read_single_channel(fr["depth"], "a uint16 depth PNG in millimetres").astype(np.float32)
            out["depth"] = np.where(raw > 0, raw / 1000.0, np.nan).astype(np.float32)
        if fr["labels"] is not None and lut is not None:
            raw = read_single_channel(fr["labels"], "a PNG of ScanNet raw category ids")
            out["labels"] = lut[raw.astype(np.int64).clip(0, 65535)]
        return out

    arrays = load_frames(idx, options, progress, read_frame, "read scannet")
    return Scene(images=arrays["images"], K=arrays["K"], c2w=np.stack([f["pose"] for f in idx.frames]),
                 depth=arrays.get("depth"), labels=arrays.get("labels"), class_names=names,
                 frame_names=[f["name"] for f in idx.frames])

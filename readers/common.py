"""What every dataset reader shares: the in-memory scene, frame selection, checks, image I/O.

A reader works in two steps so the runner can key an artifact on file contents without reading
the images: `index(path, options, log)` lists the selected frames and every file it will read
(`SceneIndex.files`), and `load(index, options, progress)` reads them into a `Scene`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from pipeline.stage import StageError

RIGID_TOL = 1e-3
"""How far a rotation may be from orthonormal (max |R^T R - I|) before a pose counts as non-rigid."""


@dataclass(frozen=True)
class ReadOptions:
    """What a reader reads from ingest's params (any object with these attributes will do; this
    one serves tests and scripts)."""

    downscale: int = 1
    frame_stride: int = 1
    max_views: int = 0
    white_background: bool = False
    classes: tuple[str, ...] = ()
    label_map: str = ""
    label_set: str = "nyu40"
    transforms_file: str = ""


@dataclass
class Scene:
    """A posed image set in our conventions (OpenCV cameras, metres, class indices)."""

    images: np.ndarray  # [N, H, W, 3] uint8
    K: np.ndarray  # [N, 3, 3] float64, pixel centre (u, v) at image coordinates (u, v)
    c2w: np.ndarray  # [N, 4, 4] float64, OpenCV camera (x right, y down, z forward)
    depth: np.ndarray | None = None  # [N, H, W] float32 metres, NaN unknown
    labels: np.ndarray | None = None  # [N, H, W] int16 index into class_names, -1 unlabelled
    class_names: list[str] = field(default_factory=list)
    background: list[float] | None = None  # RGB 0..1 the images were composited on, if any
    frame_names: list[str] = field(default_factory=list)


@dataclass
class SceneIndex:
    """The frames a reader selected and the files it will read for them."""

    root: Path
    frames: list[dict[str, Any]]
    files: list[Path]
    meta: dict[str, Any] = field(default_factory=dict)


Log = Callable[[str], None]
Progress = Callable[..., Iterable]


def no_progress(iterable: Iterable, total: int | None = None, desc: str = "", unit: str = "it") -> Iterable:
    return iterable


def require_dir(path: str | Path, key: str = "scene.path") -> Path:
    if not str(path):
        raise StageError(f"{key}: expected the path of the dataset folder, got an empty string")
    p = Path(path)
    if not p.exists():
        raise StageError(f"{key}: data path {p} does not exist")
    if not p.is_dir():
        raise StageError(f"{key}: expected a folder, {p} is a file")
    return p


def require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise StageError(f"{path}: missing; expected {what}")
    return path


def read_text(path: Path, what: str) -> str:
    """A text file's content, or a StageError naming it (missing, unreadable, not UTF-8)."""
    require_file(path, what)
    try:
        return path.read_bytes().decode("utf-8")
    except OSError as e:
        raise StageError(f"{path}: unreadable ({e.strerror or e}); expected {what}") from None
    except UnicodeDecodeError as e:
        raise StageError(f"{path}: not UTF-8 text (byte {e.start}); expected {what}") from None


def read_json(path: Path, what: str) -> Any:
    """A JSON document; NaN and Infinity literals are refused (they are not JSON)."""
    text = read_text(path, what)

    def refuse(name: str) -> Any:
        raise ValueError(f"{name} is not a JSON number")

    try:
        return json.loads(text, parse_constant=refuse)
    except ValueError as e:
        raise StageError(f"{path}: not valid JSON ({e}); expected {what}") from None
    except RecursionError:
        raise StageError(f"{path}: JSON nested too deeply; expected {what}") from None


def number(value: Any, where: str, positive: bool = False, integer: bool = False) -> float | int:
    """A finite number from a parsed file (not a bool, not a string); `positive` means > 0."""
    kind = "a positive integer" if integer and positive else "an integer" if integer else \
        "a positive number" if positive else "a finite number"
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    if ok and integer and not float(value).is_integer():
        ok = False
    if ok and not np.isfinite(float(value)):
        ok = False
    if ok and positive and not float(value) > 0:
        ok = False
    if not ok:
        raise StageError(f"{where}: expected {kind}, got {value!r}")
    return int(value) if integer else float(value)


def matrix(value: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    """A nested list of numbers as a float64 array of `shape` (finiteness is checked by the caller)."""
    try:
        if isinstance(value, (str, bytes, dict)) or value is None:
            raise TypeError
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise StageError(f"{where}: expected a {'x'.join(map(str, shape))} matrix of numbers, got {str(value)[:60]!r}") from None
    if m.shape != shape:
        raise StageError(f"{where}: expected a {'x'.join(map(str, shape))} matrix, got shape {m.shape}")
    return m


def check_intrinsics(K: np.ndarray, where: str) -> np.ndarray:
    """A pinhole K: finite, positive focal lengths."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise StageError(f"{where}: intrinsics have non-finite entries ({K.tolist()}); expected finite fx, fy, cx, cy")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise StageError(f"{where}: focal lengths fx {K[0, 0]:g}, fy {K[1, 1]:g}; expected both positive")
    return K


def select_frames(n: int, options: ReadOptions) -> list[int]:
    """Frame positions kept after `frame_stride` then `max_views`."""
    if options.frame_stride < 1:
        raise StageError(f"scene.frame_stride: expected an integer >= 1, got {options.frame_stride}")
    if options.max_views < 0:
        raise StageError(f"scene.max_views: expected 0 (all) or a positive count, got {options.max_views}")
    keep = list(range(0, n, options.frame_stride))
    if options.max_views:
        keep = keep[: options.max_views]
    return keep


def check_counts(root: Path, counts: dict[str, int]) -> None:
    """Every per-frame source of a dataset must have the same number of entries."""
    if len(set(counts.values())) > 1:
        listed = ", ".join(f"{k}: {v}" for k, v in counts.items())
        raise StageError(f"{root}: frame counts disagree ({listed}); expected one entry per frame in each")


def check_rigid(c2w: np.ndarray, where: str) -> np.ndarray:
    """A camera-to-world matrix must be a rigid transform: orthonormal rotation, bottom row 0 0 0 1."""
    m = np.asarray(c2w, dtype=np.float64)
    if m.shape != (4, 4):
        raise StageError(f"{where}: expected a 4x4 camera-to-world matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise StageError(f"{where}: pose has non-finite entries")
    if np.max(np.abs(m[3] - [0, 0, 0, 1])) > RIGID_TOL:
        raise StageError(f"{where}: pose bottom row is {m[3].tolist()}, expected [0, 0, 0, 1]")
    R = m[:3, :3]
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > RIGID_TOL or np.linalg.det(R) < 0:
        raise StageError(f"{where}: pose is not rigid (rotation off orthonormal by {err:.2e}, det "
                         f"{np.linalg.det(R):.3f}); expected an orthonormal rotation with det +1 within {RIGID_TOL}")
    m = m.copy()
    m[3] = [0, 0, 0, 1]
    return m


def opengl_to_opencv(c2w: np.ndarray) -> np.ndarray:
    """OpenGL / Blender cameras look down -z with y up; OpenCV looks down +z with y down."""
    out = np.array(c2w, dtype=np.float64, copy=True)
    out[..., :3, 1] *= -1
    out[..., :3, 2] *= -1
    return out


def read_image(path: Path, white_background: bool = False) -> tuple[np.ndarray, bool]:
    """An RGB uint8 image; RGBA is composited on white or black. Returns (image, had_alpha)."""
    import cv2

    if not path.is_file():
        raise StageError(f"{path}: missing; expected an image file")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise StageError(f"{path}: unreadable; expected a PNG or JPEG image")
    if raw.dtype == np.uint16:
        raw = (raw // 257).astype(np.uint8)
    if raw.ndim == 2:
        raw = np.repeat(raw[..., None], 3, axis=2)
    if raw.shape[2] == 4:
        rgb = raw[..., 2::-1].astype(np.float32)
        alpha = raw[..., 3:4].astype(np.float32) / 255.0
        bg = 255.0 if white_background else 0.0
        return np.clip(rgb * alpha + bg * (1 - alpha) + 0.5, 0, 255).astype(np.uint8), True
    return np.ascontiguousarray(raw[..., ::-1]), False


def read_single_channel(path: Path, what: str) -> np.ndarray:
    """A depth or label PNG as stored (uint8/uint16), first channel when it has several."""
    import cv2

    if not path.is_file():
        raise StageError(f"{path}: missing; expected {what}")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise StageError(f"{path}: unreadable; expected {what}")
    if raw.ndim == 3:
        raw = raw[..., 0] if raw.shape[2] != 3 else raw[..., 2]
    return raw


def check_same_size(sizes: Sequence[tuple[int, int]], names: Sequence[str]) -> tuple[int, int]:
    """All frames must share one (H, W); the error names the first frame that differs."""
    first = sizes[0]
    for size, name in zip(sizes, names):
        if size != first:
            raise StageError(f"{name}: image is {size[1]}x{size[0]} (WxH), expected {first[1]}x{first[0]} "
                             f"like {names[0]}; images of mixed sizes are not supported")
    return first


def scaled_size(h: int, w: int, downscale: int) -> tuple[int, int]:
    if downscale < 1:
        raise StageError(f"scene.downscale: expected an integer >= 1, got {downscale}")
    return max(1, round(h / downscale)), max(1, round(w / downscale))


def scale_K(K: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """Intrinsics for a resized image; pixel centres map as (u + 0.5) * s - 0.5."""
    sy, sx = dst_hw[0] / src_hw[0], dst_hw[1] / src_hw[1]
    out = np.array(K, dtype=np.float64, copy=True)
    out[..., 0, 0] *= sx
    out[..., 0, 1] *= sx
    out[..., 0, 2] = (out[..., 0, 2] + 0.5) * sx - 0.5
    out[..., 1, 1] *= sy
    out[..., 1, 2] = (out[..., 1, 2] + 0.5) * sy - 0.5
    return out


def resize_image(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    import cv2

    if img.shape[:2] == hw:
        return img
    return cv2.resize(img, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def resize_nearest(arr: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Depth and labels must not blend across edges: sample the nearest source pixel centre."""
    if arr.shape[:2] == hw:
        return arr
    h, w = arr.shape[:2]
    rows = np.clip(np.floor((np.arange(hw[0]) + 0.5) * h / hw[0]).astype(int), 0, h - 1)
    cols = np.clip(np.floor((np.arange(hw[1]) + 0.5) * w / hw[1]).astype(int), 0, w - 1)
    return arr[rows[:, None], cols[None, :]]


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def check_class_names(names: Sequence[str], where: str) -> list[str]:
    names = [str(n) for n in names]
    if not names:
        raise StageError(f"{where}: class list is empty; expected at least one class name")
    return names


def load_frames(index: SceneIndex, options: ReadOptions, progress: Progress,
                read_frame: Callable[[dict[str, Any]], dict[str, Any]], desc: str) -> dict[str, np.ndarray]:
    """Read every frame with `read_frame` (returns image, K and optionally depth / labels at source
    size), check sizes agree, downscale, and stack."""
    frames = []
    for fr in progress(index.frames, total=len(index.frames), desc=desc, unit="frame"):
        frame = read_frame(fr)
        check_intrinsics(frame["K"], str(fr.get("where") or fr.get("image") or frame["name"]))
        frames.append(frame)
    if not frames:
        raise StageError(f"{index.root}: no frames selected; expected at least one")
    names = [str(fr.get("image", f["name"])) for fr, f in zip(index.frames, frames)]  # errors name the file
    src_hw = check_same_size([f["image"].shape[:2] for f in frames], names)
    dst_hw = scaled_size(*src_hw, options.downscale)
    out: dict[str, np.ndarray] = {
        "images": np.stack([resize_image(f["image"], dst_hw) for f in frames]),
        "K": np.stack([scale_K(f["K"], src_hw, dst_hw) for f in frames]),
    }
    if any("depth" in f for f in frames):
        out["depth"] = np.stack([resize_nearest(f["depth"], dst_hw).astype(np.float32) if "depth" in f
                                 else np.full(dst_hw, np.nan, np.float32) for f in frames])
    if any("labels" in f for f in frames):
        out["labels"] = np.stack([resize_nearest(f["labels"], dst_hw).astype(np.int16) if "labels" in f
                                  else np.full(dst_hw, -1, np.int16) for f in frames])
    return out

"""Arrays as pictures, for `econsg show --png`: images, label maps, scalar maps, feature maps."""

from __future__ import annotations

import numpy as np


# tab20's colours, reordered so neighbouring class indices contrast; beyond 20, golden-ratio hues
BASE_PALETTE = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
    (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207), (174, 199, 232), (255, 187, 120),
    (152, 223, 138), (255, 152, 150), (197, 176, 213), (196, 156, 148), (247, 182, 210), (199, 199, 199),
    (219, 219, 141), (158, 218, 229),
)
UNLABELLED_RGB = (0, 0, 0)


def class_colour(index: int) -> tuple[int, int, int]:
    """The fixed colour of label `index` (RGB 0..255); black for unlabelled (< 0). The one palette
    of `show --png`, the report, the viewer and the query / edit pictures."""
    import colorsys

    if index < 0:
        return UNLABELLED_RGB
    if index < len(BASE_PALETTE):
        return BASE_PALETTE[index]
    h = (index * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(h, 0.65, 0.9)
    return int(r * 255), int(g * 255), int(b * 255)


def palette(num_classes: int) -> np.ndarray:
    """[C + 1, 3] u8: row c is class c, the last row unlabelled (so index -1 picks it)."""
    return np.array([class_colour(c) for c in range(num_classes)] + [UNLABELLED_RGB], dtype=np.uint8)


def labels_to_rgb(labels: np.ndarray, num_classes: int | None = None) -> np.ndarray:
    """[H, W] label indices (-1 or out of range = unlabelled, black) -> [H, W, 3] u8."""
    lab = np.asarray(labels).astype(np.int64)
    n = int(num_classes if num_classes is not None else max(int(lab.max(initial=0)) + 1, 1))
    lab = np.where((lab >= 0) & (lab < n), lab, -1)
    return palette(n)[lab]


def scalar_to_rgb(x: np.ndarray) -> np.ndarray:
    from matplotlib import colormaps

    x = np.asarray(x, dtype=np.float64)
    finite = np.isfinite(x)
    out = np.zeros(x.shape + (3,), np.uint8)
    if not finite.any():
        return out
    lo, hi = np.percentile(x[finite], [1, 99])
    t = np.clip((x - lo) / (hi - lo if hi > lo else 1.0), 0, 1)
    rgb = colormaps["viridis"](t)[..., :3]
    out[finite] = (rgb[finite] * 255).astype(np.uint8)
    return out


def features_to_rgb(f: np.ndarray) -> np.ndarray:
    """First three principal components of a (y, x, C) feature map."""
    f = np.asarray(f, dtype=np.float32)
    h, w, c = f.shape
    flat = f.reshape(-1, c)
    flat = np.nan_to_num(flat - flat.mean(0))
    _, _, vt = np.linalg.svd(flat[:: max(1, len(flat) // 4096)], full_matrices=False)
    proj = flat @ vt[:3].T
    lo, hi = np.percentile(proj, [1, 99], axis=0)
    proj = np.clip((proj - lo) / np.where(hi > lo, hi - lo, 1.0), 0, 1)
    if proj.shape[1] < 3:
        proj = np.pad(proj, ((0, 0), (0, 3 - proj.shape[1])))
    return (proj.reshape(h, w, 3) * 255).astype(np.uint8)


def to_rgb(frame: np.ndarray, num_classes: int | None = None) -> np.ndarray:
    """One frame of any of our array kinds as an (H, W, 3) uint8 picture."""
    a = np.asarray(frame)
    if a.dtype == bool:
        return np.repeat((a.astype(np.uint8) * 255)[..., None], 3, axis=-1)
    if a.ndim == 2:
        if a.dtype.kind in "iu":
            return labels_to_rgb(a, num_classes)
        return scalar_to_rgb(a)
    if a.ndim == 3:
        if a.shape[-1] == 3 and a.dtype == np.uint8:
            return a
        if a.shape[-1] == 3 and a.dtype.kind == "f" and np.nanmax(a) <= 1.0 + 1e-6 and np.nanmin(a) >= -1e-6:
            return (np.clip(np.nan_to_num(a), 0, 1) * 255).astype(np.uint8)
        if a.shape[-1] == 1:
            return to_rgb(a[..., 0], num_classes)
        return features_to_rgb(a)
    raise ValueError(f"cannot draw an array of shape {a.shape} as a picture")


def resize_nearest(img: np.ndarray, height: int) -> np.ndarray:
    if img.shape[0] == height:
        return img
    scale = height / img.shape[0]
    width = max(1, round(img.shape[1] * scale))
    rows = np.minimum((np.arange(height) / scale).astype(int), img.shape[0] - 1)
    cols = np.minimum((np.arange(width) / scale).astype(int), img.shape[1] - 1)
    return img[rows][:, cols]


def grid(tiles: list[list[np.ndarray]], pad: int = 2) -> np.ndarray:
    """Rows of tiles (each row one frame, tiles side by side), white gaps between."""
    height = max(t.shape[0] for row in tiles for t in row)
    rows = []
    for row in tiles:
        row = [resize_nearest(t, height) for t in row]
        parts = []
        for t in row:
            parts += [t, np.full((height, pad, 3), 255, np.uint8)]
        rows.append(np.concatenate(parts[:-1], axis=1))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    parts = []
    for r in rows:
        parts += [r, np.full((pad, width, 3), 255, np.uint8)]
    return np.concatenate(parts[:-1], axis=0)


def png_bytes(img: np.ndarray) -> bytes:
    """An [H, W, 3] RGB (or [H, W] grey) u8 image as PNG bytes (Pillow, a declared dependency):
    the one PNG writer, so no caller flips channels by hand."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(np.asarray(img, dtype=np.uint8))).save(buf, format="PNG")
    return buf.getvalue()


def save_png(img: np.ndarray, path) -> None:
    """Write an RGB u8 image as a PNG file, atomically (a temporary sibling renamed into place)."""
    from .atomic import write_atomic

    write_atomic(path, png_bytes(img))

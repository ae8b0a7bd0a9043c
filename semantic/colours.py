"""The colours a person reads relevancy and classes by, shared by the report, the viewer and
`econsg query`'s PNGs: one fixed relevancy scale (turbo over [0, 1], never rescaled per view, with
the selection threshold marked on its legend) and one colour per class index."""

from __future__ import annotations

import colorsys

import numpy as np

RELEVANCY_RANGE = (0.0, 1.0)  # the scale is fixed: 0.5 means the same thing in every view and scene
RELEVANCY_THRESHOLD = 0.3
"""Relevancy above which a pixel or a Gaussian matches a query (`econsg query`, `econsg view`,
`evaluate.relevancy_threshold`): chosen on the validation scene configs/val.yaml (seed 1) as the
best relevancy_miou of 0.3 / 0.4 / 0.5 / 0.6 / 0.7 (0.627 / 0.623 / 0.598 / 0.594 / 0.554,
scripts/choose_relevancy.py), never on the demo."""

# tab20's colours, reordered so neighbouring class indices contrast; beyond 20, golden-ratio hues
_BASE_PALETTE = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
    (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207), (174, 199, 232), (255, 187, 120),
    (152, 223, 138), (255, 152, 150), (197, 176, 213), (196, 156, 148), (247, 182, 210), (199, 199, 199),
    (219, 219, 141), (158, 218, 229),
)
UNLABELLED_RGB = (0, 0, 0)


def class_colour(index: int) -> tuple[int, int, int]:
    """The fixed colour of class `index` (RGB 0..255); black for unlabelled (< 0)."""
    if index < 0:
        return UNLABELLED_RGB
    if index < len(_BASE_PALETTE):
        return _BASE_PALETTE[index]
    h = (index * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(h, 0.65, 0.9)
    return int(r * 255), int(g * 255), int(b * 255)


def palette(num_classes: int) -> np.ndarray:
    """[C + 1, 3] u8: row c is class c, the last row unlabelled (so index -1 picks it)."""
    return np.array([class_colour(c) for c in range(num_classes)] + [UNLABELLED_RGB], dtype=np.uint8)


def relevancy_rgb(values: np.ndarray) -> np.ndarray:  # [...] in [0, 1] -> [..., 3] u8
    """Turbo colour of relevancy on the fixed RELEVANCY_RANGE scale (values outside are clipped)."""
    import cv2

    v = np.nan_to_num(np.asarray(values, np.float32))
    lo, hi = RELEVANCY_RANGE
    u8 = np.clip((v - lo) / (hi - lo) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    rgb = cv2.applyColorMap(u8.reshape(-1, 1), cv2.COLORMAP_TURBO)[:, 0, ::-1]
    return np.ascontiguousarray(rgb.reshape(*v.shape, 3))


def relevancy_legend(threshold: float, width: int = 256, height: int = 28) -> np.ndarray:  # [h, w, 3] u8
    """A colour bar of the fixed scale, 0 at the left, 1 at the right, with a white tick at the
    selection threshold and black ticks at every 0.25."""
    bar = np.repeat(relevancy_rgb(np.linspace(*RELEVANCY_RANGE, width))[None], height, 0)
    for t in (0.25, 0.5, 0.75):
        bar[height * 2 // 3:, int(round(t * (width - 1)))] = 0
    x = int(round(float(np.clip(threshold, 0, 1)) * (width - 1)))
    bar[:, max(x - 1, 0):x + 2] = 255
    return bar

"""The colours a person reads relevancy and classes by, shared by the report, the viewer and
`econsg query`'s PNGs: one fixed relevancy scale (turbo over [0, 1], never rescaled per view, with
the selection threshold marked on its legend); class colours are pipeline.visual's."""

from __future__ import annotations

import numpy as np

RELEVANCY_RANGE = (0.0, 1.0)  # the scale is fixed: 0.5 means the same thing in every view and scene
RELEVANCY_THRESHOLD = 0.3
"""Relevancy above which a pixel or a Gaussian matches a query (`econsg query`, `econsg view`,
`evaluate.relevancy_threshold`): chosen on the validation scene configs/val.yaml (seed 1) as the
best relevancy_miou of 0.3 / 0.4 / 0.5 / 0.6 / 0.7 (0.627 / 0.623 / 0.598 / 0.594 / 0.554,
scripts/choose_relevancy.py), never on the demo."""

from pipeline.visual import UNLABELLED_RGB, class_colour, palette  # noqa: F401 - the one class palette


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

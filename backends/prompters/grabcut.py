"""Box-prompted GrabCut (Rother et al. 2004) with OpenCV: colour GMMs + graph cut inside a box.

The box's outside is background; GrabCut fits foreground/background colour models and cuts the
box along colour edges — a CPU stand-in for SAM's box prompt. For speed each box is cut in a crop
of the image holding the box plus a margin of background context (the background model needs it).
"""

from __future__ import annotations

import cv2
import numpy as np


class GrabCutPrompter:
    name = "grabcut"

    def __init__(self, iterations: int = 5, context: float = 0.5, min_context_px: int = 8):
        self.iterations = int(iterations)
        self.context = float(context)
        self.min_context_px = int(min_context_px)

    def segment_one(self, image: np.ndarray, box, hint: np.ndarray | None = None) -> np.ndarray:
        """image [H, W, 3] uint8 RGB; box (x0, y0, x1, y1), x1/y1 exclusive -> mask [H, W] bool.

        hint: optional [H, W] bool rough mask of the object (CRR's region P). Inside the box it
        seeds the colour models (probable foreground on the hint, probable background off it;
        its eroded core is definite foreground), so the cut refines the hint's boundary instead
        of guessing the object from the box alone.
        """
        H, W = image.shape[:2]
        x0, y0, x1, y1 = (int(b) for b in box)
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(W, x1), min(H, y1)
        out = np.zeros((H, W), bool)
        if x1 - x0 < 2 or y1 - y0 < 2:
            out[y0:y1, x0:x1] = True
            return out
        pad = max(self.min_context_px, int(self.context * max(x1 - x0, y1 - y0)))
        cx0, cy0, cx1, cy1 = max(0, x0 - pad), max(0, y0 - pad), min(W, x1 + pad), min(H, y1 + pad)
        crop = np.ascontiguousarray(image[cy0:cy1, cx0:cx1, ::-1])  # OpenCV wants BGR
        h, w = crop.shape[:2]
        mask = np.full((h, w), cv2.GC_BGD, np.uint8)
        inner = (slice(y0 - cy0, y1 - cy0), slice(x0 - cx0, x1 - cx0))
        mask[inner] = cv2.GC_PR_FGD
        if hint is not None:
            h_crop = np.asarray(hint[cy0:cy1, cx0:cx1], bool)
            core = cv2.erode(h_crop.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            box_mask = np.zeros_like(h_crop)
            box_mask[inner] = True
            mask[box_mask & ~h_crop] = cv2.GC_PR_BGD
            mask[box_mask & core] = cv2.GC_FGD
        if (mask == cv2.GC_BGD).sum() < 16:
            # The box fills the image: the box border is the only hint of background there is.
            mask[:2, :] = mask[-2:, :] = mask[:, :2] = mask[:, -2:] = cv2.GC_PR_BGD
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        # GrabCut's k-means initialisation draws from OpenCV's global RNG: seed it per box so the
        # masks (and so the cached artifact) are reproducible.
        cv2.setRNGSeed(0)
        try:
            cv2.grabCut(crop, mask, None, bgd, fgd, self.iterations, cv2.GC_INIT_WITH_MASK)
        except cv2.error:
            # Too few pixels for the colour models: the box itself is the best answer.
            out[y0:y1, x0:x1] = True
            return out
        fg = (mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)
        out[cy0:cy1, cx0:cx1] = fg
        return out

    def segment(self, image: np.ndarray, boxes: np.ndarray, hints: np.ndarray | None = None) -> np.ndarray:
        """image [H, W, 3] u8; boxes [B, 4]; hints optional [B, H, W] bool -> masks [B, H, W] bool."""
        H, W = image.shape[:2]
        masks = np.zeros((len(boxes), H, W), bool)
        for i, b in enumerate(boxes):
            masks[i] = self.segment_one(image, b, None if hints is None else hints[i])
        return masks

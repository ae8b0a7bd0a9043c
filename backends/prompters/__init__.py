"""Region prompters: an image and boxes in, one mask per box out (CRR step d).

    prompter.segment(image, boxes) -> masks
    image: [H, W, 3] uint8 RGB; boxes: [B, 4] int x0, y0, x1, y1 (x1, y1 exclusive) -> [B, H, W] bool

`grabcut` (OpenCV, CPU default) and `sam` (transformers' SamModel from a local checkpoint).
"""

from __future__ import annotations

from pipeline.stage import StageError


def make_prompter(backend: str, checkpoint: str = "", iterations: int = 3):
    if backend == "grabcut":
        from backends.prompters.grabcut import GrabCutPrompter

        return GrabCutPrompter(iterations=iterations)
    if backend == "sam":
        from backends.prompters.sam import SamPrompter

        return SamPrompter(checkpoint, key="prompt.checkpoint")
    raise StageError(f"prompt.backend: unknown prompter {backend!r}; expected 'grabcut' or 'sam'")

"""Box-prompted SAM (Kirillov et al. 2023) with transformers' SamModel / SamProcessor, local only.

The image embedding is computed once per image; all its boxes are decoded in batches. With
`multimask_output` the mask of highest predicted IoU among SAM's three is kept.
"""

from __future__ import annotations

import numpy as np
import torch

from backends.text import read_model_type
from pipeline.stage import StageError


class SamPrompter:
    name = "sam"

    def __init__(self, checkpoint: str, key: str = "prompt.checkpoint", multimask: bool = True, batch: int = 32):
        path = read_model_type(checkpoint, key, "sam")
        from transformers import SamModel, SamProcessor

        try:
            self.processor = SamProcessor.from_pretrained(str(path), local_files_only=True)
        except (OSError, ValueError) as e:
            raise StageError(f"{key}: {path} has no SAM preprocessor_config.json ({e})") from None
        self.model = SamModel.from_pretrained(str(path), local_files_only=True).eval()
        self.multimask = multimask
        self.batch = int(batch)

    def segment(self, image: np.ndarray, boxes: np.ndarray) -> np.ndarray:  # -> [B, H, W] bool
        H, W = image.shape[:2]
        masks = np.zeros((len(boxes), H, W), bool)
        if len(boxes) == 0:
            return masks
        inputs = self.processor(images=image, return_tensors="pt")
        with torch.inference_mode():
            embedding = self.model.get_image_embeddings(inputs["pixel_values"])
        for s in range(0, len(boxes), self.batch):
            chunk = [[float(b) for b in box] for box in np.asarray(boxes[s:s + self.batch])]
            prompt = self.processor(images=image, input_boxes=[chunk], return_tensors="pt")
            with torch.inference_mode():
                out = self.model(image_embeddings=embedding, input_boxes=prompt["input_boxes"],
                                 multimask_output=self.multimask)
            full = self.processor.image_processor.post_process_masks(
                out.pred_masks, prompt["original_sizes"], prompt["reshaped_input_sizes"])[0]  # [b, m, H, W]
            best = out.iou_scores[0].argmax(dim=-1)  # [b]
            picked = full[torch.arange(full.shape[0]), best]
            masks[s:s + len(chunk)] = picked.numpy().astype(bool)
        return masks

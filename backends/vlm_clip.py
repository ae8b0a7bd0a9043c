"""Dense MaskCLIP-style features from a local transformers CLIP checkpoint.

MaskCLIP (Zhou et al., ECCV 2022) reads dense, text-aligned features out of CLIP's ViT without
training: in the last transformer layer the query-key attention pools every patch towards the
global token, but the value path keeps each patch's own content. So for each patch token x
entering the last layer we take out_proj(v_proj(layer_norm1(x))), skip the residual and the MLP,
and map it through post_layernorm and the visual projection into the joint text-image space.
The patch grid is bilinearly resized to the feature resolution and L2-normalised.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from backends.text import load_clip


class MaskCLIPFeatures:
    """Callable: image [H, W, 3] uint8 -> features [fh, fw, D] float32, unit rows."""

    def __init__(self, checkpoint: str, key: str = "features.checkpoint", short_side: int = 336):
        self.model, _, self.mean, self.std = load_clip(str(checkpoint), key)
        self.patch = int(self.model.config.vision_config.patch_size)
        self.dim = int(self.model.config.projection_dim)
        self.short_side = int(short_side)

    def _input(self, image: np.ndarray) -> torch.Tensor:  # image [H, W, 3] u8 -> [1, 3, h, w]
        H, W = image.shape[:2]
        scale = self.short_side / min(H, W)
        h = max(self.patch, int(round(H * scale / self.patch)) * self.patch)
        w = max(self.patch, int(round(W * scale / self.patch)) * self.patch)
        x = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
        x = (x.astype(np.float32) / 255.0 - self.mean) / self.std
        return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None]

    def __call__(self, image: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
        vm = self.model.vision_model
        last = vm.encoder.layers[-1]
        captured: dict[str, torch.Tensor] = {}

        def grab_input(module, args, kwargs):
            captured["x"] = args[0] if args else kwargs["hidden_states"]

        pixels = self._input(image)
        handle = last.register_forward_pre_hook(grab_input, with_kwargs=True)
        try:
            with torch.inference_mode():
                vm(pixel_values=pixels, interpolate_pos_encoding=True)
                x = captured["x"]  # [1, 1 + n, C]: the tokens entering the last layer
                v = last.self_attn.out_proj(last.self_attn.v_proj(last.layer_norm1(x)))
                dense = self.model.visual_projection(vm.post_layernorm(v))[0, 1:]  # [n, D], patches only
        finally:
            handle.remove()
        gh, gw = pixels.shape[2] // self.patch, pixels.shape[3] // self.patch
        grid = dense.reshape(gh, gw, -1).permute(2, 0, 1)[None]
        grid = F.interpolate(grid, size=tuple(out_hw), mode="bilinear", align_corners=False)[0]
        grid = F.normalize(grid, dim=0)
        return grid.permute(1, 2, 0).float().numpy()

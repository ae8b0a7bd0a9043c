"""The one owner of the Gaussian parameter names and shapes (no torch: stages import it at the top).

A fitted scene is stored (the `splat_rgb` artifact, PLY export, edits) as STORED arrays; training
splits the SH coefficients into their DC band and the rest (TRAINED), which take different
learning rates.
"""

from __future__ import annotations

# name -> (shape after the Gaussian axis, what it holds)
SHAPES = {
    "means": ((3,), "centre xyz, world units"),
    "log_scales": ((3,), "log of the three axis scales"),
    "quats": ((4,), "rotation quaternion wxyz, unnormalised"),
    "opacity_logits": ((), "inverse sigmoid of the opacity"),
    "sh": (("K", 3), "SH coefficients per colour channel, K = (degree + 1)^2"),
}
GEOMETRY = ("means", "log_scales", "quats", "opacity_logits")
"""What places and shapes a Gaussian (everything but its colour)."""
STORED = GEOMETRY + ("sh",)
"""The arrays of a stored scene, in order."""
TRAINED = GEOMETRY + ("sh_dc", "sh_rest")
"""The optimised tensors of `gaussians.model.GaussianModel`, in order (sh = sh_dc ++ sh_rest)."""

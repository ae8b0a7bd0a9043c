"""3D Gaussians: parameters and activations, spherical harmonics, density control, losses, PLY.

The building blocks of the Gaussian-fitting stages (`splat_rgb`, `splat_semantic`), after
Kerbl et al., "3D Gaussian Splatting for Real-Time Radiance Field Rendering" (2023).
"""

from gaussians.model import GaussianModel, knn_initial_scales
from gaussians.sh import eval_sh, num_sh_coeffs, rgb_to_sh, sh_to_rgb

__all__ = ["GaussianModel", "knn_initial_scales", "eval_sh", "num_sh_coeffs", "rgb_to_sh", "sh_to_rgb"]

"""3D Gaussians: parameters and activations, spherical harmonics, density control, losses, PLY.

The building blocks of the Gaussian-fitting stages (`splat_rgb`, `splat_semantic`), after
Kerbl et al., "3D Gaussian Splatting for Real-Time Radiance Field Rendering" (2023).
`gaussians.params` owns the parameter names (no torch); the rest imports torch, so importing the
package itself stays light and its modules are imported where used.
"""

__all__ = ["GaussianModel", "knn_initial_scales", "eval_sh", "num_sh_coeffs", "rgb_to_sh", "sh_to_rgb"]


def __getattr__(name: str):  # the old package-level names, imported on first use
    if name in ("GaussianModel", "knn_initial_scales"):
        from gaussians import model

        return getattr(model, name)
    if name in ("eval_sh", "num_sh_coeffs", "rgb_to_sh", "sh_to_rgb"):
        from gaussians import sh

        return getattr(sh, name)
    raise AttributeError(f"module 'gaussians' has no attribute {name!r}")

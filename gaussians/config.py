"""The 3DGS fit's own config: `gaussians.train.fit` reads it, `splat_rgb` nests it (`splat_rgb.train`).

Torch-free, so a stage module can import it at its top. Defaults are the 3DGS reference's (its
30000-iteration schedule); the stage sets its CPU defaults over them and says why.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from pipeline.config import between, non_negative, positive, unit

@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of `gaussians.train.fit`; defaults are those of the 3DGS reference."""

    iterations: int = 30_000
    """Optimisation steps (one training view each). Every schedule below is a fraction of the run,
    so it scales with this."""
    lr_means_init: float = 1.6e-4
    """Initial position learning rate, times the scene extent (1.1 x camera-centre radius)."""
    lr_means_final: float = 1.6e-6
    """Final position learning rate, times the scene extent; log-linear decay over the run."""
    lr_sh_dc: float = 2.5e-3
    """Learning rate of the SH DC (base colour) coefficients (3DGS: 2.5e-3 over 30000 steps)."""
    lr_sh_rest: float = 2.5e-3 / 20.0
    """Learning rate of the higher SH bands (3DGS: 2.5e-3 / 20)."""
    lr_opacity: float = 0.05
    """Learning rate of the opacity logits."""
    lr_scales: float = 5e-3
    """Learning rate of the log scales (3DGS: 5e-3 over 30000 steps)."""
    lr_quats: float = 1e-3
    """Learning rate of the rotation quaternions."""
    lambda_dssim: float = 0.2
    """Weight of D-SSIM in the loss (1 - lambda) L1 + lambda D-SSIM."""
    sh_degree: int = 3
    """Highest SH degree of the view-dependent colour (0..3)."""
    sh_increase_frac: float = 1_000 / 30_000
    """Raise the active SH degree by one every this fraction of the run (3DGS: every 1000 of 30000)."""
    densify_from_frac: float = 500 / 30_000
    """Density control starts after this fraction of the run (3DGS: iteration 500 of 30000)."""
    densify_until_frac: float = 15_000 / 30_000
    """Density control and opacity resets stop after this fraction (3DGS: 15000 of 30000)."""
    densify_interval_frac: float = 100 / 30_000
    """Density control runs every this fraction of the run (3DGS: every 100 iterations)."""
    densify_min_interval: int = 1
    """Lower bound on the densification interval in iterations, so the gradient statistics of a short
    run still average over several views."""
    opacity_reset_frac: float = 3_000 / 30_000
    """Opacities are reset to 0.01 every this fraction of the run; 0 disables (3DGS: 0.1, every 3000
    of 30000)."""
    densify_grad_threshold: float = 2e-4
    """Mean view-space positional gradient (NDC units) above which a Gaussian is cloned or split."""
    percent_dense: float = 0.01
    """Gaussians larger than this fraction of the scene extent are split, smaller ones cloned."""
    min_opacity: float = 0.005
    """Gaussians less opaque than this are pruned at each density-control step."""
    max_world_size: float = 0.1
    """After the first opacity reset, Gaussians larger than this fraction of the extent are pruned."""
    max_screen_size: float = 0.0
    """Gaussians whose projected radius exceeds this many pixels are pruned after the first opacity
    reset (0 = off; 3DGS: 20)."""
    max_gaussians: int = 0
    """Cap on the number of Gaussians (0 = none); growth keeps the highest-gradient candidates."""
    random_background: bool = False
    """Render training views over a random colour (only for scenes whose images have no background,
    i.e. ingest's `background` is null): it penalises see-through regions."""
    seed: int = 0
    """Seed of the view order, the split samples and the random backgrounds."""
    coarse_frac: float = 0.0
    """Coarse-to-fine: the first this fraction of the run renders and compares at 1/`coarse_factor`
    of the image size (training images area-averaged, intrinsics scaled); 0 = off, every iteration
    at full size (3DGS). A departure from the paper's fit, measured both ways in the README."""
    coarse_factor: int = 2
    """Downsampling factor of the coarse iterations (see `coarse_frac`)."""

    # checked when a config loads (pipeline/config.py)
    RANGES: ClassVar[dict] = {
        "iterations": between(1), "sh_degree": between(0, 3), "sh_increase_frac": unit(),
        "lr_means_init": non_negative(), "lr_means_final": non_negative(), "lr_sh_dc": non_negative(),
        "lr_sh_rest": non_negative(), "lr_opacity": non_negative(), "lr_scales": non_negative(),
        "lr_quats": non_negative(), "lambda_dssim": unit(), "densify_from_frac": unit(),
        "densify_until_frac": unit(), "densify_interval_frac": unit(), "densify_min_interval": between(1),
        "opacity_reset_frac": unit(), "densify_grad_threshold": non_negative(), "percent_dense": positive(),
        "min_opacity": unit(), "max_world_size": positive(), "max_screen_size": non_negative(),
        "max_gaussians": non_negative(), "coarse_frac": unit(), "coarse_factor": between(1),
    }

"""Differentiable 3D Gaussian rasteriser (3DGS rules, Kerbl et al. 2023), CPU tiles or gsplat on CUDA.

    from raster import render, RenderResult
    res = render(
        means,       # [N, 3] world
        quats,       # [N, 4] wxyz, need not be normalised
        scales,      # [N, 3] linear (already exp'ed)
        opacities,   # [N] in (0, 1) (already sigmoid'ed)
        colors,      # [N, C], any C >= 1 (RGB, latents, or both concatenated)
        viewmat,     # [4, 4] world -> camera, OpenCV (x right, y down, z forward)
        K,           # [3, 3] pixels; the centre of pixel (row v, col u) is at (u, v)
        width, height,
        background=None,  # [C] or None (= zeros); image = sum_i w_i c_i + T_final * background
        near=0.01,        # Gaussians with camera z <= near are culled
        backend="auto",   # "auto" | "cpu" | "reference" | "gsplat" | "torch"
    )
    res.image    # [H, W, C]
    res.alpha    # [H, W] accumulated alpha, 1 - T_final
    res.depth    # [H, W] expected camera z, sum_i w_i z_i / alpha (0 where alpha = 0)
    res.means2d  # [N, 2] projected centres (pixels); retain_grad() is already called, so after
                 # backward res.means2d.grad is the screen-space positional gradient (pixel units;
                 # 3DGS densification uses it scaled by (W/2, H/2))
    res.radii    # [N] int32 3-sigma radius in pixels, 0 = culled / not visible

Everything is differentiable w.r.t. means, quats, scales, opacities and colors, through image,
alpha and depth. float32 by default; float64 works (gradcheck).

Rules: EWA projection Sigma' = J W Sigma W^T J^T + 0.3 I (px^2), Jacobian at a point clamped to
1.3x the field of view; 3-sigma radius; 16x16 tiles, per-tile depth-sorted lists (a Gaussian
reaches the tiles its 3-sigma square touches); front-to-back compositing with
alpha = min(0.99, opacity * exp(-0.5 d^T Sigma'^-1 d)), alpha < 1/255 skipped, and a pixel stops
before the Gaussian that would take its transmittance below 1e-4.

Backends:
- "cpu": C++ tile rasteriser with a hand-written backward (raster/csrc), 16-pixel tile rows as
  SIMD vectors, tiles spread over torch.get_num_threads() threads. Built on first use into
  build/raster_ext/<cpu tag> (prebuild: `python -m raster.build`); if it cannot be built, the pure
  PyTorch tile rasteriser ("torch") after a one-line warning. On a shared machine run with
  OMP_WAIT_POLICY=PASSIVE: idle torch OpenMP workers otherwise spin and starve the busy thread.
- "reference": dense, every Gaussian against every pixel; small sizes only (tests).
- "gsplat": gsplat.rasterization on CUDA tensors.
- "auto": gsplat when the inputs are on CUDA and gsplat imports, else "cpu".
"""

from raster.render import RenderResult, render

__all__ = ["render", "RenderResult"]

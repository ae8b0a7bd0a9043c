"""EWA projection against a direct numpy evaluation of 3DGS's formulas."""

from __future__ import annotations

import math

import numpy as np
import torch

from raster.project import project, quat_to_rotmat
from raster_scenes import mixed_scene


def test_quaternion_is_normalised_and_rotates():
    q = torch.tensor([[2.0, 0.0, 0.0, 2.0]], dtype=torch.float64)  # 90 degrees about z, unnormalised
    R = quat_to_rotmat(q)[0]
    torch.testing.assert_close(R @ torch.tensor([1.0, 0, 0], dtype=torch.float64),
                               torch.tensor([0.0, 1.0, 0], dtype=torch.float64))


def test_projection_matches_numpy_ewa():
    s = mixed_scene(40, 3, 64, 48, seed=4)
    proj = project(s["means"], s["quats"], s["scales"], s["viewmat"], s["K"], 64, 48)
    V, K = s["viewmat"].numpy(), s["K"].numpy()
    checked = 0
    for i in range(40):
        p = V[:3, :3] @ s["means"][i].numpy() + V[:3, 3]
        if p[2] <= 0.01:
            assert proj.radii[i] == 0
            continue
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        np.testing.assert_allclose(proj.means2d[i].numpy(), [fx * p[0] / p[2] + cx, fy * p[1] / p[2] + cy])
        x_lim = ((64 - cx) / fx + 0.15 * 64 / fx, cx / fx + 0.15 * 64 / fx)
        y_lim = ((48 - cy) / fy + 0.15 * 48 / fy, cy / fy + 0.15 * 48 / fy)
        tx = p[2] * min(x_lim[0], max(-x_lim[1], p[0] / p[2]))
        ty = p[2] * min(y_lim[0], max(-y_lim[1], p[1] / p[2]))
        J = np.array([[fx / p[2], 0, -fx * tx / p[2] ** 2], [0, fy / p[2], -fy * ty / p[2] ** 2]])
        R = quat_to_rotmat(s["quats"][i : i + 1])[0].numpy()
        S = np.diag(s["scales"][i].numpy())
        cov = J @ V[:3, :3] @ R @ S @ S @ R.T @ V[:3, :3].T @ J.T + 0.3 * np.eye(2)
        conic = np.linalg.inv(cov)
        np.testing.assert_allclose(proj.conics[i].numpy(), [conic[0, 0], conic[0, 1], conic[1, 1]], rtol=1e-9)
        np.testing.assert_allclose(proj.depths[i].item(), p[2])
        if proj.radii[i] > 0:
            # 3DGS's largest-eigenvalue estimate, floored at sqrt(0.1) above the mean
            mid = 0.5 * (cov[0, 0] + cov[1, 1])
            lam = mid + math.sqrt(max(0.1, mid * mid - np.linalg.det(cov)))
            assert lam >= np.linalg.eigvalsh(cov).max() - 1e-12
            assert proj.radii[i] == math.ceil(3 * math.sqrt(lam))
            checked += 1
    assert checked > 20


def test_tile_rect_covers_exactly_the_tiles_the_radius_reaches():
    s = mixed_scene(60, 3, 70, 40, seed=9)
    proj = project(s["means"], s["quats"], s["scales"], s["viewmat"], s["K"], 70, 40)
    for i in torch.nonzero(proj.radii > 0).squeeze(1).tolist():
        u, v = proj.means2d[i].tolist()
        r = int(proj.radii[i])
        cols = [x for x in range(70) if u - r <= x <= u + r]
        rows = [y for y in range(40) if v - r <= y <= v + r]
        assert proj.tile_rect[i].tolist() == [cols[0] // 16, cols[-1] // 16, rows[0] // 16, rows[-1] // 16]

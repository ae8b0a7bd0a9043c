import numpy as np
import pycolmap
import pytest
import torch

from geometry.alignment import (Similarity, apply_similarity, fit_similarity, fit_similarity_from_poses,
                                transform_c2w)
from geometry.cameras import (backproject, c2w_from_colmap, colmap_from_c2w, colmap_pinhole_params,
                              k_from_colmap_pinhole, opencv_from_opengl, project, visible)


def _random_rotation(rng):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _camera(rng, width=40, height=30):
    K = np.array([[35.0, 0.0, (width - 1) / 2 + 0.7], [0.0, 33.0, (height - 1) / 2 - 0.4], [0.0, 0.0, 1.0]])
    c2w = np.eye(4)
    c2w[:3, :3] = _random_rotation(rng)
    c2w[:3, 3] = rng.normal(size=3)
    return K, c2w


def test_project_inverts_backproject_numpy_and_torch():
    rng = np.random.default_rng(0)
    K, c2w = _camera(rng)
    depth = rng.uniform(0.5, 4.0, size=(30, 40))
    points = backproject(depth, K, c2w)
    uv, z = project(points.reshape(-1, 3), K, c2w)
    v, u = np.mgrid[0:30, 0:40]
    np.testing.assert_allclose(uv, np.stack([u, v], -1).reshape(-1, 2), atol=1e-9)
    np.testing.assert_allclose(z, depth.reshape(-1), atol=1e-9)

    points_t = backproject(torch.tensor(depth), torch.tensor(K), torch.tensor(c2w))
    np.testing.assert_allclose(points_t.numpy(), points, atol=1e-12)
    uv_t, z_t = project(points_t.reshape(-1, 3), torch.tensor(K), torch.tensor(c2w))
    np.testing.assert_allclose(uv_t.numpy(), uv, atol=1e-9)


def test_project_centre_pixel_convention_and_gradient():
    K = np.array([[100.0, 0, 49.5], [0, 100.0, 29.5], [0, 0, 1]])  # 100 x 60 image, centred
    uv, z = project(np.array([[0.0, 0.0, 2.0], [0.1, -0.05, 1.0]]), K, np.eye(4))
    np.testing.assert_allclose(uv, [[49.5, 29.5], [59.5, 24.5]])
    np.testing.assert_allclose(z, [2.0, 1.0])
    points = torch.tensor([[0.2, 0.1, 2.0]], dtype=torch.float64, requires_grad=True)
    uv_t, _ = project(points, torch.tensor(K), torch.eye(4, dtype=torch.float64))
    uv_t[0, 0].backward()
    np.testing.assert_allclose(points.grad.numpy(), [[50.0, 0.0, -5.0]])  # d(fx x / z)


def test_visible_tests_frustum_and_occlusion():
    K = np.array([[20.0, 0, 9.5], [0, 20.0, 9.5], [0, 0, 1]])
    depth = np.full((20, 20), 2.0)
    depth[:, :10] = np.nan
    points = np.array([
        [0.2, 0.0, 2.0],    # on the surface
        [0.2, 0.0, 1.0],    # in front of it
        [0.2, 0.0, 2.5],    # behind it: occluded
        [0.2, 0.0, 2.08],   # behind, within 5 %
        [-0.2, 0.0, 1.0],   # unknown depth there
        [5.0, 0.0, 1.0],    # outside the image
        [0.2, 0.0, -1.0],   # behind the camera
    ])
    expected = [True, True, False, True, False, False, False]
    np.testing.assert_array_equal(visible(points, K, np.eye(4), depth, rel_tol=0.05), expected)
    seen_t = visible(torch.tensor(points), torch.tensor(K), torch.eye(4, dtype=torch.float64), torch.tensor(depth), 0.05)
    np.testing.assert_array_equal(seen_t.numpy(), expected)


def test_colmap_conversions_match_pycolmap_camera():
    rng = np.random.default_rng(1)
    K, c2w = _camera(rng)
    params = colmap_pinhole_params(K)
    np.testing.assert_allclose(k_from_colmap_pinhole(params), K)
    camera = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 0.0, 40, 30)
    camera.params = params
    R_cw, t_cw = colmap_from_c2w(c2w)
    np.testing.assert_allclose(c2w_from_colmap(R_cw, t_cw), c2w, atol=1e-12)
    point = np.array([0.3, -0.2, 0.0]) + c2w[:3, 3] + 2.0 * c2w[:3, 2]
    xy_colmap = camera.img_from_cam(R_cw @ point + t_cw)
    uv, _ = project(point[None], K, c2w)
    np.testing.assert_allclose(np.asarray(xy_colmap).ravel() - 0.5, uv[0], atol=1e-9)


def test_opencv_from_opengl_looks_down_minus_z():
    c2w_gl = np.eye(4)
    c2w_gl[:3, 3] = [0, 0, 3]  # OpenGL camera at z=3 looking at the origin along -z
    K = np.array([[10.0, 0, 4.5], [0, 10.0, 4.5], [0, 0, 1]])
    uv, z = project(np.array([[0.0, 0.0, 0.0], [0.0, 0.3, 0.0]]), K, opencv_from_opengl(c2w_gl))
    np.testing.assert_allclose(z, [3.0, 3.0])
    np.testing.assert_allclose(uv, [[4.5, 4.5], [4.5, 3.5]])  # world +y (OpenGL up) is image up


def test_fit_similarity_recovers_transform():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(12, 3))
    R = _random_rotation(rng)
    dst = 2.5 * src @ R.T + np.array([1.0, -2.0, 0.5])
    sim = fit_similarity(src, dst)
    assert sim.scale == pytest.approx(2.5)
    np.testing.assert_allclose(sim.R, R, atol=1e-9)
    np.testing.assert_allclose(apply_similarity(sim, src), dst, atol=1e-9)


def test_fit_similarity_from_collinear_cameras_uses_orientations():
    rng = np.random.default_rng(3)
    R = _random_rotation(rng)
    src = np.stack([np.eye(4)] * 5)
    for i, pose in enumerate(src):
        pose[:3, :3] = _random_rotation(rng)
        pose[:3, 3] = [0.3 * i, 0.0, 0.0]  # a straight track: rotation about it is unobservable
    true = Similarity(0.5, R, np.array([0.0, 1.0, 2.0]))
    dst = transform_c2w(true, src)
    sim = fit_similarity_from_poses(src, dst)
    assert sim.scale == pytest.approx(0.5)
    np.testing.assert_allclose(sim.R, R, atol=1e-9)
    np.testing.assert_allclose(transform_c2w(sim, src), dst, atol=1e-9)

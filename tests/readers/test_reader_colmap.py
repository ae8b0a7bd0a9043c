import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.stage import StageError
from readers import colmap
from readers.common import ReadOptions
from tests.readers.reader_helpers import noise_image, orbit_c2w, project, write_rgb

W, H = 24, 18
POINTS = np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.4], [-0.4, 0.1, -0.3]])


def make_colmap(root, n=3, model="PINHOLE", params=(20.0, 22.0, 12.0, 9.0), sparse="sparse/0"):
    """A text model whose observations are exact COLMAP projections (pixel centres at +0.5)."""
    c2w = orbit_c2w(n)
    fx, fy, cx, cy = (params[0], params[0], params[1], params[2]) if model.startswith("SIMPLE") else params[:4]
    d = root / sparse
    d.mkdir(parents=True)
    (d / "cameras.txt").write_text(f"1 {model} {W} {H} {' '.join(map(str, params))}\n")
    lines, obs = [], []
    for i in range(n):
        w2c = np.linalg.inv(c2w[i])
        qx, qy, qz, qw = Rotation.from_matrix(w2c[:3, :3]).as_quat()
        t = w2c[:3, 3]
        lines.append(f"{i + 1} {qw} {qx} {qy} {qz} {t[0]} {t[1]} {t[2]} 1 img{i}.png")
        pc = POINTS @ w2c[:3, :3].T + t
        uv = pc[:, :2] / pc[:, 2:] * [fx, fy] + [cx, cy]
        lines.append(" ".join(f"{u} {v} {k + 1}" for k, (u, v) in enumerate(uv)))
        obs.append(uv)
        write_rgb(root / "images" / f"img{i}.png", noise_image(H, W, i))
    (d / "images.txt").write_text("\n".join(lines) + "\n")
    (d / "points3D.txt").write_text("".join(
        f"{k + 1} {p[0]} {p[1]} {p[2]} 200 100 50 0.1 " + " ".join(f"{i + 1} {k}" for i in range(n)) + "\n"
        for k, p in enumerate(POINTS)))
    return c2w, np.array(obs)


def _read(path, **kw):
    opts = ReadOptions(**kw)
    return colmap.load(colmap.index(path, opts), opts)


def test_poses_and_pixel_convention(tmp_path):
    c2w, obs = make_colmap(tmp_path)
    s = _read(tmp_path)
    assert s.images.shape == (3, H, W, 3) and s.depth is None and s.labels is None
    np.testing.assert_allclose(s.c2w, c2w, atol=1e-6)
    np.testing.assert_allclose(s.K[0], [[20, 0, 11.5], [0, 22, 8.5], [0, 0, 1]])
    for i in range(3):
        uv, z = project(s.K[i], s.c2w[i], POINTS)
        np.testing.assert_allclose(uv, obs[i] - 0.5, atol=1e-5)
        assert (z > 0).all()
    assert {p.name for p in colmap.index(tmp_path).files} >= {"cameras.txt", "images.txt", "points3D.txt", "img1.png"}


def test_distortion_free_radial_and_flat_sparse(tmp_path):
    make_colmap(tmp_path, model="SIMPLE_RADIAL", params=(20.0, 12.0, 9.0, 0.0), sparse="sparse")
    s = _read(tmp_path, max_views=2)
    assert s.images.shape[0] == 2
    np.testing.assert_allclose(s.K[0], [[20, 0, 11.5], [0, 20, 8.5], [0, 0, 1]])


def test_errors(tmp_path):
    with pytest.raises(StageError, match="does not exist"):
        colmap.index(tmp_path / "none")
    make_colmap(tmp_path, model="SIMPLE_RADIAL_FISHEYE", params=(20.0, 12.0, 9.0, 0.1))
    with pytest.raises(StageError, match="camera model SIMPLE_RADIAL_FISHEYE not supported"):
        colmap.index(tmp_path)
    other = tmp_path / "b"
    make_colmap(other)
    (other / "images" / "img2.png").write_bytes(b"junk")
    with pytest.raises(StageError, match="img2.png: unreadable"):
        _read(other)
    empty = tmp_path / "c"
    (empty / "images").mkdir(parents=True)
    with pytest.raises(StageError, match="no COLMAP model"):
        colmap.index(empty)

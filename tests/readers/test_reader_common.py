import numpy as np
import pytest

from pipeline.stage import StageError
from readers.common import (ReadOptions, check_counts, check_rigid, check_same_size, opengl_to_opencv, read_image,
                            resize_nearest, scale_K, scaled_size, select_frames)
from tests.readers.reader_helpers import write_rgb


def test_check_rigid_accepts_a_rotation_and_rejects_the_rest():
    a = 0.3
    m = np.eye(4)
    m[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    m[:3, 3] = [1, 2, 3]
    np.testing.assert_allclose(check_rigid(m, "x"), m)
    scaled = m.copy()
    scaled[:3, :3] *= 1.01
    with pytest.raises(StageError, match=r"pose.txt:3: pose is not rigid"):
        check_rigid(scaled, "pose.txt:3")
    bottom = m.copy()
    bottom[3] = [0, 0, 1, 1]
    with pytest.raises(StageError, match="bottom row"):
        check_rigid(bottom, "p")
    mirror = m.copy()
    mirror[:3, 0] *= -1
    with pytest.raises(StageError, match="det"):
        check_rigid(mirror, "p")
    with pytest.raises(StageError, match="non-finite"):
        check_rigid(np.full((4, 4), np.inf), "p")


def test_scale_K_maps_pixel_centres():
    K = np.array([[600.0, 0, 599.5], [0, 600.0, 339.5], [0, 0, 1]])
    K4 = scale_K(K, (680, 1200), (170, 300))
    np.testing.assert_allclose(K4, [[150, 0, 149.5], [0, 150, 84.5], [0, 0, 1]])
    # a point seen at source pixel centre (u, v) lands at ((u + 0.5) / 4 - 0.5, ...)
    ray = np.array([0.1, -0.05, 1.0])
    uv, uv4 = K @ ray, K4 @ ray
    np.testing.assert_allclose(uv4[:2], (uv[:2] + 0.5) / 4 - 0.5)


def test_resize_nearest_never_blends():
    depth = np.zeros((4, 6), np.float32)
    depth[:, 3:] = 5.0
    small = resize_nearest(depth, (2, 3))
    assert set(np.unique(small)) <= {0.0, 5.0}
    assert small.shape == (2, 3)
    big = resize_nearest(np.arange(4).reshape(2, 2), (4, 4))
    np.testing.assert_array_equal(big, [[0, 0, 1, 1], [0, 0, 1, 1], [2, 2, 3, 3], [2, 2, 3, 3]])


def test_select_frames_stride_then_max():
    assert select_frames(10, ReadOptions(frame_stride=3)) == [0, 3, 6, 9]
    assert select_frames(10, ReadOptions(frame_stride=2, max_views=3)) == [0, 2, 4]
    with pytest.raises(StageError, match="scene.frame_stride"):
        select_frames(10, ReadOptions(frame_stride=0))
    with pytest.raises(StageError, match="scene.downscale"):
        scaled_size(10, 10, 0)


def test_counts_and_sizes_name_the_culprit(tmp_path):
    with pytest.raises(StageError, match=r"images: 3, depth: 2"):
        check_counts(tmp_path, {"images": 3, "depth": 2})
    with pytest.raises(StageError, match=r"b.png: image is 5x4 \(WxH\), expected 6x4"):
        check_same_size([(4, 6), (4, 5)], ["a.png", "b.png"])


def test_read_image_rgba_and_unreadable(tmp_path):
    rgba = np.zeros((2, 2, 4), np.uint8)
    rgba[0, 0] = [255, 0, 0, 255]  # opaque red
    write_rgb(tmp_path / "a.png", rgba)
    white, had_alpha = read_image(tmp_path / "a.png", white_background=True)
    black, _ = read_image(tmp_path / "a.png", white_background=False)
    assert had_alpha
    assert white[0, 0].tolist() == [255, 0, 0] and white[1, 1].tolist() == [255, 255, 255]
    assert black[1, 1].tolist() == [0, 0, 0]
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(StageError, match=r"bad.png: unreadable"):
        read_image(tmp_path / "bad.png")
    with pytest.raises(StageError, match=r"gone.png: missing"):
        read_image(tmp_path / "gone.png")


def test_opengl_to_opencv_flips_y_and_z():
    gl = np.eye(4)
    cv = opengl_to_opencv(gl)
    np.testing.assert_array_equal(np.diag(cv), [1, -1, -1, 1])

import json
import math

import numpy as np
import pytest

from pipeline.stage import StageError
from readers import transforms
from readers.common import ReadOptions, opengl_to_opencv
from tests.readers.reader_helpers import SHARED_DATA, noise_image, orbit_c2w, project, write_gray, write_rgb

LEGO = SHARED_DATA / "lego"


def _read(path, log=lambda m: None, **kw):
    opts = ReadOptions(**kw)
    return transforms.load(transforms.index(path, opts, log), opts)


def test_lego_blender_file():
    if not (LEGO / "transforms_train.json").is_file():
        pytest.skip(f"lego missing at {LEGO}")
    s = _read(LEGO, white_background=True, max_views=12)
    assert s.images.shape == (12, 200, 200, 3) and s.depth is None and s.labels is None
    f = 100 / math.tan(0.5 * 0.6911112070083618)
    np.testing.assert_allclose(s.K[0], [[f, 0, 99.5], [0, f, 99.5], [0, 0, 1]])
    assert s.background == [1.0, 1.0, 1.0]
    assert s.images[:, 0, 0].min() == 255  # corners are empty: composited on white
    meta = json.loads((LEGO / "transforms_train.json").read_text())
    np.testing.assert_allclose(s.c2w[3], opengl_to_opencv(np.array(meta["frames"][3]["transform_matrix"])))
    for K, c2w in zip(s.K, s.c2w):
        # Blender cameras look at the object at the origin: it projects to the image centre, in front
        uv, z = project(K, c2w, np.zeros((1, 3)))
        np.testing.assert_allclose(uv[0], [99.5, 99.5], atol=0.5)
        assert z[0] > 2
    black = _read(LEGO, max_views=1)
    assert black.images[0, 0, 0].tolist() == [0, 0, 0] and black.background == [0.0, 0.0, 0.0]


def make_transforms(root, n=4, h=10, w=14, extra=None, frames_extra=None):
    """A nerfstudio-style file with explicit COLMAP-convention intrinsics, depth and labels."""
    c2w_cv = orbit_c2w(n)
    frames = []
    for i in range(n):
        write_rgb(root / "images" / f"f{i}.png", noise_image(h, w, i))
        write_gray(root / "depth" / f"f{i}.png", np.full((h, w), 1500, np.uint16))
        lab = np.zeros((h, w), np.uint8)
        lab[:, : w // 2] = 2
        lab[0, 0] = 1
        write_gray(root / "sem" / f"f{i}.png", lab)
        fr = {"file_path": f"images/f{i}.png", "transform_matrix": opengl_to_opencv(c2w_cv[i]).tolist(),
              "depth_file_path": f"depth/f{i}.png", "semantic_file_path": f"sem/f{i}.png"}
        fr.update((frames_extra or {}).get(i, {}))
        frames.append(fr)
    meta = {"fl_x": 20.0, "fl_y": 21.0, "cx": w / 2, "cy": h / 2, "w": w, "h": h, "depth_scale": 0.002,
            "semantic_classes": ["unlabelled", "chair", "table"], "semantic_ignore_index": 0, "frames": frames}
    meta.update(extra or {})
    (root / "transforms.json").write_text(json.dumps(meta))
    return c2w_cv


def test_nerfstudio_file_with_depth_and_labels(tmp_path):
    c2w_cv = make_transforms(tmp_path)
    s = _read(tmp_path)
    np.testing.assert_allclose(s.c2w, c2w_cv, atol=1e-9)
    np.testing.assert_allclose(s.K[0], [[20, 0, 6.5], [0, 21, 4.5], [0, 0, 1]])  # COLMAP +0.5 centres removed
    np.testing.assert_allclose(s.depth, 3.0)
    assert s.class_names == ["chair", "table"]
    assert s.labels[0, 0, 0] == 0 and s.labels[0, 5, 1] == 1 and s.labels[0, 5, 10] == -1
    assert s.background is None
    half = _read(tmp_path, downscale=2)
    assert half.images.shape == (4, 5, 7, 3) and half.labels.shape == (4, 5, 7)


def test_missing_frame_is_skipped_with_a_warning(tmp_path):
    make_transforms(tmp_path)
    (tmp_path / "images" / "f2.png").unlink()
    logged = []
    s = _read(tmp_path, log=logged.append)
    assert s.images.shape[0] == 3
    assert len(logged) == 1 and "frames[2]" in logged[0] and "skipped" in logged[0]


def test_bad_transforms(tmp_path):
    make_transforms(tmp_path, extra={"semantic_classes": []})
    with pytest.raises(StageError, match="semantic_classes: class list is empty"):
        transforms.index(tmp_path)
    bad = orbit_c2w(1)[0]
    bad[:3, :3] *= 2
    make_transforms(tmp_path, frames_extra={1: {"transform_matrix": bad.tolist()}})
    with pytest.raises(StageError, match=r"frames\[1\].transform_matrix: pose is not rigid"):
        transforms.index(tmp_path)
    make_transforms(tmp_path)
    write_rgb(tmp_path / "images" / "f3.png", noise_image(8, 14, 3))
    with pytest.raises(StageError, match=r"frames\[3\]: image is 14x8, expected 14x10"):
        _read(tmp_path)
    make_transforms(tmp_path)
    (tmp_path / "images" / "f1.png").write_bytes(b"\x89PNG broken")
    with pytest.raises(StageError, match="f1.png: unreadable"):
        _read(tmp_path)
    make_transforms(tmp_path, frames_extra={2: {"depth_file_path": "depth/none.png"}})
    with pytest.raises(StageError, match="none.png missing"):
        transforms.index(tmp_path)
    make_transforms(tmp_path, extra={"semantic_classes": ["unlabelled", "chair"]})
    with pytest.raises(StageError, match="class index 2 outside semantic_classes"):
        _read(tmp_path)
    with pytest.raises(StageError, match="does not exist"):
        transforms.index(tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(StageError, match="no transforms.json or transforms_train.json"):
        transforms.index(empty)


def test_mixed_sizes_without_declared_size(tmp_path):
    make_transforms(tmp_path, extra={"w": None, "h": None})
    write_rgb(tmp_path / "images" / "f3.png", noise_image(8, 14, 3))
    with pytest.raises(StageError, match=r"images/f3.png: image is 14x8 \(WxH\), expected 14x10"):
        _read(tmp_path)


def test_opencv_distortion_is_removed(tmp_path):
    make_transforms(tmp_path)
    plain = _read(tmp_path)
    make_transforms(tmp_path, extra={"k1": -0.3})
    undistorted = _read(tmp_path)
    np.testing.assert_allclose(undistorted.K, plain.K)
    assert np.abs(undistorted.images.astype(int) - plain.images.astype(int)).mean() > 5
    make_transforms(tmp_path, extra={"camera_model": "OPENCV_FISHEYE"})
    with pytest.raises(StageError, match="camera_model OPENCV_FISHEYE not supported"):
        _read(tmp_path)

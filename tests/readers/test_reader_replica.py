import json

import numpy as np
import pytest

from pipeline.stage import StageError
from readers import replica
from readers.common import ReadOptions
from tests.readers.reader_helpers import SHARED_DATA, noise_image, orbit_c2w, reproject_depth, write_gray, write_rgb

ROOM0 = SHARED_DATA / "replica" / "room0"


def _read(path, **kw):
    opts = ReadOptions(**kw)
    return replica.load(replica.index(path, opts), opts)


@pytest.fixture(scope="module")
def room0():
    if not ROOM0.is_dir():
        pytest.skip(f"Replica room0 missing at {ROOM0}")
    return _read(ROOM0, downscale=4)


def test_room0_shapes_and_intrinsics(room0):
    assert room0.images.shape == (20, 170, 300, 3)
    assert room0.depth.shape == (20, 170, 300) and room0.depth.dtype == np.float32
    np.testing.assert_allclose(room0.K[0], [[150, 0, 149.5], [0, 150, 84.5], [0, 0, 1]])
    finite = np.isfinite(room0.depth)
    assert finite.mean() > 0.95 and 0.1 < np.nanmedian(room0.depth) < 6
    assert room0.labels is None and len(room0.class_names) == 101 and "base cabinet" in room0.class_names


def test_room0_poses_are_opencv(room0):
    # a surface seen in frame 0 lands at its own depth in later frames; flipping y/z axes breaks it
    for b in (5, 19):
        inside, rel = reproject_depth(room0.depth[0], room0.K[0], room0.c2w[0], room0.depth[b], room0.K[b],
                                      room0.c2w[b], step=3)
        assert inside > 0.8 and np.median(rel) < 0.01 and np.mean(rel < 0.02) > 0.9
    flip = np.diag([1.0, -1, -1, 1])
    _, rel = reproject_depth(room0.depth[0], room0.K[0], room0.c2w[0] @ flip, room0.depth[5], room0.K[5],
                             room0.c2w[5] @ flip, step=3)
    assert np.mean(rel < 0.02) < 0.6


def test_room0_stride_and_raw_inputs():
    if not ROOM0.is_dir():
        pytest.skip(f"Replica room0 missing at {ROOM0}")
    idx = replica.index(ROOM0, ReadOptions(frame_stride=5, max_views=3))
    assert [f["name"] for f in idx.frames] == ["frame000000.jpg", "frame000005.jpg", "frame000010.jpg"]
    names = {p.name for p in idx.files}
    assert {"traj.txt", "cam_params.json", "depth000010.png", "frame000005.jpg"} <= names
    assert "frame000001.jpg" not in names


def make_replica(root, n=3, h=12, w=16, labels=True):
    """A tiny NICE-SLAM-layout scene: noise images, a flat depth of 2 m, a class id pattern."""
    c2w = orbit_c2w(n)
    for i in range(n):
        write_rgb(root / "results" / f"frame{i:06d}.jpg", noise_image(h, w, i))
        write_gray(root / "results" / f"depth{i:06d}.png", np.full((h, w), 2 * 6553.5, np.uint16))
        if labels:
            lab = np.zeros((h, w), np.uint8)
            lab[:, w // 2:] = 7  # Replica id 7 -> third entry below
            lab[0, 0] = 99  # an id not in the class list reads as unlabelled
            write_gray(root / "semantic_class" / f"semantic_class_{i}.png", lab)
    (root / "traj.txt").write_text("\n".join(" ".join(f"{v:.12f}" for v in m.ravel()) for m in c2w) + "\n")
    (root / "cam_params.json").write_text(json.dumps({"camera": {"w": w, "h": h, "fx": 10.0, "fy": 10.0,
                                                                 "cx": (w - 1) / 2, "cy": (h - 1) / 2, "scale": 6553.5}}))
    (root / "info_semantic.json").write_text(json.dumps({"classes": [
        {"id": 3, "name": "wall"}, {"id": 5, "name": "indoor-plant"}, {"id": 7, "name": "tv-screen"}]}))
    return c2w


def test_tiny_scene_with_semantic_nerf_labels(tmp_path):
    c2w = make_replica(tmp_path)
    s = _read(tmp_path, downscale=2)
    assert s.images.shape == (3, 6, 8, 3)
    np.testing.assert_allclose(s.c2w, c2w, atol=1e-9)
    np.testing.assert_allclose(s.depth, 2.0, rtol=1e-6)
    assert s.class_names == ["wall", "indoor plant", "tv screen"]
    assert s.labels[0, 0, 0] == -1 and s.labels[0, 3, 7] == 2 and s.labels[0, 3, 0] == -1


def test_count_mismatch(tmp_path):
    make_replica(tmp_path)
    (tmp_path / "results" / "depth000002.png").unlink()
    with pytest.raises(StageError, match=r"frame counts disagree \(images: 3, poses in traj.txt: 3, depth: 2"):
        replica.index(tmp_path)


def test_pose_count_mismatch(tmp_path):
    make_replica(tmp_path)
    lines = (tmp_path / "traj.txt").read_text().splitlines()
    (tmp_path / "traj.txt").write_text("\n".join(lines[:2]))
    with pytest.raises(StageError, match="poses in traj.txt: 2"):
        replica.index(tmp_path)


def test_non_rigid_pose_names_the_line(tmp_path):
    make_replica(tmp_path)
    lines = (tmp_path / "traj.txt").read_text().splitlines()
    vals = [float(v) for v in lines[1].split()]
    vals[0] *= 1.5
    lines[1] = " ".join(map(str, vals))
    (tmp_path / "traj.txt").write_text("\n".join(lines))
    with pytest.raises(StageError, match=r"traj.txt:2: pose is not rigid"):
        replica.index(tmp_path)
    lines[1] = "1 2 3"
    (tmp_path / "traj.txt").write_text("\n".join(lines))
    with pytest.raises(StageError, match=r"traj.txt:2: expected 16 numbers"):
        replica.index(tmp_path)


def test_missing_and_unreadable(tmp_path):
    with pytest.raises(StageError, match="does not exist"):
        replica.index(tmp_path / "nowhere")
    make_replica(tmp_path)
    (tmp_path / "results" / "frame000001.jpg").write_bytes(b"garbage")
    with pytest.raises(StageError, match=r"frame000001.jpg: unreadable"):
        _read(tmp_path)
    (tmp_path / "cam_params.json").unlink()
    with pytest.raises(StageError, match=r"cam_params.json: missing"):
        replica.index(tmp_path)


def test_mixed_image_sizes(tmp_path):
    make_replica(tmp_path)
    (tmp_path / "cam_params.json").write_text(json.dumps({"camera": {"fx": 10.0, "fy": 10.0, "cx": 7.5, "cy": 5.5}}))
    write_rgb(tmp_path / "results" / "frame000002.jpg", noise_image(10, 16, 2))
    with pytest.raises(StageError, match=r"frame000002.jpg: image is 16x10 \(WxH\), expected 16x12"):
        _read(tmp_path)


def test_empty_class_list(tmp_path):
    make_replica(tmp_path)
    (tmp_path / "info_semantic.json").write_text(json.dumps({"classes": []}))
    with pytest.raises(StageError, match="class list is empty"):
        _read(tmp_path)

import numpy as np
import pytest

from pipeline.stage import StageError
from readers import scannet
from readers.common import ReadOptions
from tests.readers.reader_helpers import SHARED_DATA, noise_image, orbit_c2w, write_gray, write_rgb

TSV = "id\traw_category\tcategory\tcount\tnyu40id\teigen13id\tnyuClass\tnyu40class\n" \
      "1\twall\twall\t1\t1\t12\twall\twall\n2\tchair\tchair\t1\t5\t4\tchair\tchair\n" \
      "22\tbook\tbook\t1\t23\t2\tbook\tbooks\n"


def make_scannet(root, n=3, color_hw=(16, 20), depth_hw=(8, 10), labels=True):
    c2w = orbit_c2w(n)
    for i in range(n):
        write_rgb(root / "color" / f"{i}.jpg", noise_image(*color_hw, i))
        depth = np.full(depth_hw, 1250, np.uint16)
        depth[0, 0] = 0
        write_gray(root / "depth" / f"{i}.png", depth)
        np.savetxt(root / "pose" / f"{i}.txt" if (root / "pose").is_dir() else _mk(root / "pose") / f"{i}.txt", c2w[i])
        if labels:
            lab = np.zeros(depth_hw, np.uint16)
            lab[:, depth_hw[1] // 2:] = 2  # raw chair -> nyu40 5
            lab[0, 1] = 22  # books: nyu40 23, not among the 20 benchmark classes
            write_gray(root / "label-filt" / f"{i}.png", lab)
    _mk(root / "intrinsic")
    K = np.eye(4)
    K[:3, :3] = [[18.0, 0, 9.5], [0, 18.0, 7.5], [0, 0, 1]]
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", K)
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", K)
    (root / "scannetv2-labels.combined.tsv").write_text(TSV)
    return c2w


def _mk(p):
    p.mkdir(parents=True, exist_ok=True)
    return p


def _read(path, log=lambda m: None, **kw):
    opts = ReadOptions(**kw)
    return scannet.load(scannet.index(path, opts, log), opts)


def test_depth_resized_to_colour_and_labels_mapped(tmp_path):
    c2w = make_scannet(tmp_path)
    s = _read(tmp_path)
    assert s.images.shape == (3, 16, 20, 3) and s.depth.shape == (3, 16, 20) and s.labels.shape == (3, 16, 20)
    np.testing.assert_allclose(s.c2w, c2w, atol=1e-9)
    assert np.isnan(s.depth[0, :2, :2]).all() and np.nanmax(np.abs(s.depth - 1.25)) < 1e-6
    assert len(s.class_names) == 40 and s.class_names[4] == "chair"
    assert s.labels[0, 5, 15] == 4 and s.labels[0, 5, 2] == -1 and s.labels[0, 0, 2] == 22
    s20 = _read(tmp_path, label_set="scannet20", downscale=2)
    assert len(s20.class_names) == 20 and s20.class_names[4] == "chair"
    assert s20.labels[0, 0, 1] == -1 and s20.images.shape == (3, 8, 10, 3)
    np.testing.assert_allclose(s20.K[0, 0], [9.0, 0, 4.5])


def test_label_map_from_shared_meta(tmp_path):
    tsv = SHARED_DATA / "meta" / "scannetv2-labels.combined.tsv"
    if not tsv.is_file():
        pytest.skip(f"ScanNet label map missing at {tsv}")
    make_scannet(tmp_path)
    (tmp_path / "scannetv2-labels.combined.tsv").unlink()
    s = _read(tmp_path, label_map=str(tsv), label_set="scannet20")
    assert s.class_names[:3] == ["wall", "floor", "cabinet"]
    assert s.labels[0, 5, 15] == s.class_names.index("chair")
    (tmp_path / "elsewhere").mkdir()
    with pytest.raises(StageError, match="scene.label_map"):
        scannet.index(tmp_path)


def test_invalid_pose_skipped_non_rigid_rejected(tmp_path):
    make_scannet(tmp_path)
    np.savetxt(tmp_path / "pose" / "1.txt", np.full((4, 4), -np.inf))
    logged = []
    s = _read(tmp_path, log=logged.append)
    assert s.images.shape[0] == 2 and "1.txt" in logged[0]
    bad = orbit_c2w(3)[2]
    bad[3] = [0, 0, 0, 2]
    np.savetxt(tmp_path / "pose" / "2.txt", bad)
    with pytest.raises(StageError, match=r"2.txt: pose bottom row"):
        scannet.index(tmp_path)


def test_count_mismatch(tmp_path):
    make_scannet(tmp_path)
    (tmp_path / "depth" / "2.png").unlink()
    with pytest.raises(StageError, match=r"color: 3, pose: 3, depth: 2"):
        scannet.index(tmp_path)
    with pytest.raises(StageError, match="does not exist"):
        scannet.index(tmp_path / "nope")

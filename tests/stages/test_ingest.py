import dataclasses
import json

import numpy as np
import pytest

from pipeline.stage import Context, Inputs, StageError, key_params, memory_artifact
from stages import ingest
from tests.readers.reader_helpers import SHARED_DATA, noise_image, orbit_c2w, write_gray, write_rgb

SCHEMA = {  # name: (dims, dtype) from docs/stages.md
    "images": (4, np.uint8), "K": (3, np.float64), "c2w": (3, np.float64), "depth": (3, np.float32),
    "labels": (3, np.int16), "class_names": (1, None), "train": (1, np.int64), "test": (1, np.int64),
}
ATTRS = {"format", "has_depth", "has_labels", "width", "height", "num_views", "background"}


ROOM = {"seed", "width", "height", "num_views", "fov_deg", "ceiling", "supersample", "layout", "novel_views"}


def _run(log=None, **kw):
    """ingest with the room's own options (scene.synthetic.*) given flat, as the tests read."""
    from readers.synthetic import RoomOptions

    room = {k: kw.pop(k) for k in list(kw) if k in ROOM}
    if room:
        kw["synthetic"] = RoomOptions(**room)
    out = ingest.run(ingest.Params(**kw), Inputs({}), Context(log=log))
    return out, memory_artifact("ingest", out)


def test_params_are_documented_and_paths_stay_out_of_the_key():
    src = open(ingest.__file__).read()
    for f in dataclasses.fields(ingest.Params):
        assert f'    {f.name}:' in src and '"""' in src.split(f"    {f.name}:", 1)[1].splitlines()[1]
    keys = key_params(ingest.Params(path="/somewhere"))
    assert "path" not in keys and "label_map" not in keys and keys["test_every"] == 8
    assert ingest.INPUTS == () and isinstance(ingest.VERSION, int)


def test_synthetic_outputs_match_the_schema():
    out, a = _run(num_views=16, width=64, height=48)
    assert set(a.names()) == set(SCHEMA)
    for name, (ndim, dtype) in SCHEMA.items():
        arr = out.arrays[name]
        assert arr.data.ndim == ndim == len(arr.dims), name
        if dtype is not None:
            assert arr.data.dtype == dtype, name
    assert out.arrays["images"].dims == ("view", "y", "x", "rgb")
    assert out.arrays["class_names"].dims == ("class",)
    assert ATTRS <= set(out.attrs) and json.dumps(out.attrs)
    assert out.attrs["has_depth"] and out.attrs["has_labels"] and out.attrs["background"] is None
    assert (out.attrs["width"], out.attrs["height"], out.attrs["num_views"]) == (64, 48, 16)
    assert a.np("test").tolist() == [0, 8] and len(a.np("train")) == 14
    assert not set(a.np("test")) & set(a.np("train"))
    names = a.strings("class_names")
    assert names[:2] == ["floor", "wall"] and "sofa" in names and "plant" in names
    assert a.np("labels").max() < len(names)


def test_synthetic_downscale_stride_and_max_views():
    _, full = _run(num_views=8, width=64, height=48)
    out, a = _run(num_views=8, width=64, height=48, downscale=2, frame_stride=2, max_views=3, test_every=0)
    assert a["images"].shape == (3, 24, 32, 3) and a["test"].shape == (0,)
    np.testing.assert_allclose(a["c2w"], full["c2w"][[0, 2, 4]])
    np.testing.assert_allclose(a["K"][0, 0, 0] * 2, full["K"][0, 0, 0])
    assert ingest.raw_inputs(ingest.Params()) == []


def test_unknown_format_lists_the_valid_ones():
    with pytest.raises(StageError, match=r"scene.format: unknown format 'nerf'; expected one of synthetic, replica, "
                                         r"scannet, colmap, transforms"):
        _run(format="nerf")
    with pytest.raises(StageError, match="scene.format"):
        ingest.raw_inputs(ingest.Params(format="nerf"))


def test_missing_path(tmp_path):
    for fmt in ("replica", "scannet", "colmap", "transforms"):
        with pytest.raises(StageError, match="does not exist"):
            _run(format=fmt, path=str(tmp_path / "gone"))
        with pytest.raises(StageError, match="scene.path"):
            _run(format=fmt, path="")


def test_split_guards():
    with pytest.raises(StageError, match="scene.test_every"):
        ingest.split(4, 1)
    train, test = ingest.split(20, 5)
    assert test.tolist() == [0, 5, 10, 15] and len(train) == 16


def _tiny_transforms(root, n=3, sizes=None):
    c2w = orbit_c2w(n)
    frames = []
    for i in range(n):
        h, w = (sizes or {}).get(i, (8, 12))
        rgba = np.concatenate([noise_image(h, w, i), np.full((h, w, 1), 255, np.uint8)], -1)
        rgba[0, 0, 3] = 0
        write_rgb(root / f"r_{i}.png", rgba)
        gl = c2w[i].copy()
        gl[:3, 1:3] *= -1
        frames.append({"file_path": f"./r_{i}", "transform_matrix": gl.tolist()})
    (root / "transforms.json").write_text(json.dumps({"camera_angle_x": 0.8, "frames": frames}))
    return c2w


def test_transforms_through_the_stage(tmp_path):
    c2w = _tiny_transforms(tmp_path)
    (tmp_path / "r_1.png").unlink()
    logged = []
    out, a = _run(log=logged.append, format="transforms", path=str(tmp_path), white_background=True, test_every=2,
                  classes=("lego", "table"))
    assert a["images"].shape == (2, 8, 12, 3) and a["images"][0, 0, 0].tolist() == [255, 255, 255]
    assert np.isnan(a["depth"]).all() and (a["labels"] == -1).all()
    assert a.strings("class_names") == ["lego", "table"] and not out.attrs["has_labels"]
    assert out.attrs["background"] == [1.0, 1.0, 1.0] and not out.attrs["has_depth"]
    np.testing.assert_allclose(a["c2w"], c2w[[0, 2]], atol=1e-9)
    assert any("r_1" in m for m in logged)
    files = ingest.raw_inputs(ingest.Params(format="transforms", path=str(tmp_path)))
    assert sorted(p.name for p in files) == ["r_0.png", "r_2.png", "transforms.json"]


def test_transforms_mixed_sizes_is_an_error(tmp_path):
    _tiny_transforms(tmp_path, sizes={2: (9, 12)})
    with pytest.raises(StageError, match="r_2.png: image is 12x9"):
        _run(format="transforms", path=str(tmp_path))


def test_classes_conflict_with_dataset_labels(tmp_path):
    for i in range(2):
        write_rgb(tmp_path / "results" / f"frame{i:06d}.jpg", noise_image(6, 8, i))
        write_gray(tmp_path / "semantic_class" / f"semantic_class_{i}.png", np.ones((6, 8), np.uint8))
    (tmp_path / "traj.txt").write_text("\n".join(" ".join(map(str, m.ravel())) for m in orbit_c2w(2)))
    (tmp_path / "cam_params.json").write_text(json.dumps({"camera": {"fx": 5, "fy": 5, "cx": 3.5, "cy": 2.5}}))
    (tmp_path / "info_semantic.json").write_text(json.dumps({"classes": [{"id": 1, "name": "sofa"}]}))
    out, a = _run(format="replica", path=str(tmp_path), test_every=0)
    assert a.strings("class_names") == ["sofa"] and (a["labels"] == 0).all() and out.attrs["has_labels"]
    assert not out.attrs["has_depth"]
    with pytest.raises(StageError, match="scene.classes"):
        _run(format="replica", path=str(tmp_path), classes=("chair",))


def test_room0_config_values():
    room0 = SHARED_DATA / "replica" / "room0"
    if not room0.is_dir():
        pytest.skip(f"Replica room0 missing at {room0}")
    out, a = _run(format="replica", path=str(room0), downscale=4, test_every=5)
    assert (out.attrs["width"], out.attrs["height"], out.attrs["num_views"]) == (300, 170, 20)
    assert a.np("test").tolist() == [0, 5, 10, 15] and out.attrs["has_depth"] and not out.attrs["has_labels"]
    assert len(ingest.raw_inputs(ingest.Params(format="replica", path=str(room0)))) == 43

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.stages._textured_room import ingest_artifact
from geometry.cameras import opencv_from_opengl, project
from pipeline.stage import ArtifactView, Context, Inputs, Outputs, StageError, memory_artifact
from readers.synthetic import RoomOptions
from stages import sfm

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


@pytest.fixture(scope="module")
def room8():
    return ingest_artifact(num_views=8)


def _with(ingest: ArtifactView, **arrays) -> ArtifactView:
    """The same ingest with some arrays replaced."""
    return ArtifactView("ingest", "test", {**{n: ingest[n] for n in ingest.names()}, **arrays}, ingest.attrs)


def _run(ingest, **params) -> Outputs:
    return sfm.run(sfm.Params(**params), Inputs({"ingest": ingest}), Context(threads=2))


def _array(out: Outputs, name: str) -> np.ndarray:
    return out.arrays[name].data


def _track_errors(out: Outputs, ingest) -> np.ndarray:
    """Pixel distance between each stored observation and its point projected with ingest poses."""
    points = _array(out, "points").astype(np.float64)
    ptr, views, xy = _array(out, "track_ptr"), _array(out, "track_view"), _array(out, "track_xy")
    K, c2w = ingest.np("K"), ingest.np("c2w")
    point_of_obs = np.repeat(np.arange(len(points)), np.diff(ptr))
    errors = np.empty(len(views))
    for view in np.unique(views):
        sel = views == view
        uv, z = project(points[point_of_obs[sel]], K[view], c2w[view])
        assert (z > 0).all()
        errors[sel] = np.linalg.norm(uv - xy[sel], axis=-1)
    return errors


def _check_schema(out: Outputs) -> None:
    points, ptr = _array(out, "points"), _array(out, "track_ptr")
    assert points.dtype == np.float32 and points.shape[1] == 3
    assert _array(out, "colors").dtype == np.uint8 and _array(out, "colors").shape == points.shape
    assert _array(out, "errors").shape == (len(points),)
    assert ptr.dtype == np.int64 and ptr[0] == 0 and ptr[-1] == len(_array(out, "track_view"))
    assert len(ptr) == len(points) + 1 and (np.diff(ptr) >= 2).all()
    assert _array(out, "track_view").dtype == np.int32 and _array(out, "track_xy").dtype == np.float32
    assert out.attrs["num_points"] == len(points)
    assert out.attrs["mean_track_length"] == pytest.approx(np.diff(ptr).mean())


def test_known_poses_triangulate_on_the_surfaces(room8):
    ingest, room = room8
    ingest = _with(ingest, train=np.array([0, 1, 2, 4, 5, 6]), test=np.array([3, 7]))
    out = _run(ingest)
    _check_schema(out)
    train, test = ingest.np("train"), ingest.np("test")
    assert out.attrs["registered_views"] == len(train) == 6 and out.attrs["unregistered_views"] == []
    views = _array(out, "track_view")
    assert set(np.unique(views)) == set(train.tolist()) and not np.isin(views, test).any()
    points = _array(out, "points").astype(np.float64)
    assert len(points) > 300
    surface_error = room.surface_distance(points)
    assert np.median(surface_error) < 0.01  # room is 4 m across
    assert np.percentile(surface_error, 90) < 0.05
    assert out.attrs["mean_reprojection_error"] < 1.5
    track_errors = _track_errors(out, ingest)
    assert np.median(track_errors) < 0.5 and track_errors.max() < 4.0
    # colours are the images' colours at the observations
    images = ingest.np("images")
    xy = np.round(_array(out, "track_xy")).astype(int)
    first = _array(out, "track_ptr")[:-1]
    sampled = images[views[first], xy[first, 1], xy[first, 0]].astype(float)
    assert np.median(np.abs(sampled - _array(out, "colors")).mean(-1)) < 25


def test_mapping_recovers_poses_up_to_similarity(room8):
    ingest, room = room8
    out = _run(ingest, use_known_poses=False, matcher="sequential", sequential_overlap=4)
    _check_schema(out)
    assert out.attrs["poses"] == "mapped" and out.attrs["frame"] == "ingest"
    assert out.attrs["registered_views"] == 8
    # COLMAP's own frame has an arbitrary scale; the fit brings it back to within millimetres
    assert abs(np.log(out.attrs["alignment_scale"])) > 0.05
    assert out.attrs["alignment_centre_rmse"] < 0.02
    assert np.median(room.surface_distance(_array(out, "points").astype(np.float64))) < 0.03
    assert out.attrs["mean_reprojection_error"] < 1.5
    assert np.median(_track_errors(out, ingest)) < 2.0


def test_without_poses_maps_in_colmap_frame(room8):
    ingest = _with(room8[0], c2w=np.full((8, 4, 4), np.nan))
    out = _run(ingest, matcher="sequential", sequential_overlap=3)
    assert out.attrs["poses"] == "mapped" and out.attrs["frame"] == "colmap"
    assert out.attrs["registered_views"] == 8


def test_too_few_views_and_points_stop_with_the_views_named(room8):
    ingest = _with(room8[0], train=np.array([2, 3, 4]), test=np.array([0, 1, 5, 6, 7]))
    with pytest.raises(StageError, match="at least 2 training views, got 1"):
        _run(_with(ingest, train=np.array([2])))
    # a flat grey image has no features, so nothing registers
    blank = _with(ingest, images=np.full_like(ingest.np("images"), 128))
    with pytest.raises(StageError, match=r"0 of 3 training views registered.*unregistered views: \[2, 3, 4\]"):
        _run(blank)
    with pytest.raises(StageError, match=r"sfm.min_points: \d+ points survived.*expected at least 100000"):
        _run(ingest, min_points=100_000)
    with pytest.raises(StageError, match="sfm.matcher"):
        _run(ingest, matcher="vocabtree")


def _replica_ingest(scale: float = 0.25):
    root = DATA / "replica" / "room0"
    if not (root / "traj.txt").exists():
        pytest.skip(f"{root} missing (Replica room0 fixture)")
    cam = json.loads((root / "cam_params.json").read_text())["camera"]
    width, height = int(cam["w"] * scale), int(cam["h"] * scale)
    frames = sorted((root / "results").glob("frame*.jpg"))
    images = np.stack([cv2.resize(cv2.imread(str(f)), (width, height), interpolation=cv2.INTER_AREA)[..., ::-1]
                       for f in frames])
    depth = np.stack([cv2.resize(cv2.imread(str(f).replace("frame", "depth").replace(".jpg", ".png"), cv2.IMREAD_UNCHANGED),
                                 (width, height), interpolation=cv2.INTER_NEAREST) / cam["scale"] for f in frames])
    sx, sy = width / cam["w"], height / cam["h"]
    K = np.array([[cam["fx"] * sx, 0, (cam["cx"] + 0.5) * sx - 0.5], [0, cam["fy"] * sy, (cam["cy"] + 0.5) * sy - 0.5], [0, 0, 1]])
    return _ingest(images, K, np.loadtxt(root / "traj.txt").reshape(-1, 4, 4), test_every=5, depth=depth)


def _ingest(images, K, c2w, test_every, depth=None):
    views = np.arange(len(images))
    out = Outputs()
    out.add("images", images, ("view", "y", "x", "rgb"))
    out.add("K", np.repeat(K[None], len(images), 0), ("view", "r", "c"))
    out.add("c2w", c2w, ("view", "r", "c"))
    out.add("train", np.setdiff1d(views, views[::test_every]), ("train_view",))
    out.add("test", views[::test_every], ("test_view",))
    if depth is not None:
        out.add("depth", depth.astype(np.float32), ("view", "y", "x"))
    return memory_artifact("ingest", out)


def test_replica_room0_registers_every_view_and_agrees_with_depth():
    ingest = _replica_ingest()
    out = _run(ingest)
    assert out.attrs["registered_views"] == 16
    assert out.attrs["num_points"] > 200
    assert out.attrs["mean_reprojection_error"] < 1.0
    points = _array(out, "points").astype(np.float64)
    ptr, views = _array(out, "track_ptr"), _array(out, "track_view")
    depth, K, c2w = ingest.np("depth"), ingest.np("K"), ingest.np("c2w")
    rel = []
    for p, view in enumerate(views[ptr[:-1]]):
        uv, z = project(points[p][None], K[view], c2w[view])
        col, row = np.round(uv[0]).astype(int)
        rel.append(abs(z[0] - depth[view, row, col]) / depth[view, row, col])
    assert np.median(rel) < 0.03  # triangulated from SIFT alone, checked against the sensor depth


def test_lego_registers_its_training_views():
    root = DATA / "lego"
    if not (root / "transforms_train.json").exists():
        pytest.skip(f"{root} missing (NeRF-synthetic lego fixture)")
    meta = json.loads((root / "transforms_train.json").read_text())
    # half the views keeps the test short; all 100 (87 training) register in about 5 s
    frames = meta["frames"][::2]
    images, c2w = [], []
    for frame in frames:
        rgba = cv2.imread(str(root / f"{frame['file_path']}.png"), cv2.IMREAD_UNCHANGED)[..., [2, 1, 0, 3]] / 255.0
        images.append(np.round(255 * (rgba[..., :3] * rgba[..., 3:] + 1 - rgba[..., 3:])).astype(np.uint8))
        c2w.append(opencv_from_opengl(np.array(frame["transform_matrix"])))
    size = images[0].shape[0]
    focal = 0.5 * size / np.tan(0.5 * meta["camera_angle_x"])
    K = np.array([[focal, 0, (size - 1) / 2], [0, focal, (size - 1) / 2], [0, 0, 1]])
    ingest = _ingest(np.stack(images), K, np.stack(c2w), test_every=8)
    out = _run(ingest)
    # sparser views leave the odd one with no overlapping neighbour
    assert out.attrs["registered_views"] >= 0.95 * len(ingest.np("train"))
    assert out.attrs["mean_reprojection_error"] < 1.0
    assert out.attrs["num_points"] > 1000
    points = _array(out, "points")
    # the lego sits inside [-1.3, 1.3]^3 with cameras 4 m out; a few two-view mismatches stray
    assert np.percentile(np.abs(points).max(-1), 99) < 1.4


def test_synthetic_room_registers_every_training_view():
    from stages import ingest as ingest_stage

    # the demo room at half its views (so twice the baseline), to keep the test short
    params = ingest_stage.Params(format="synthetic", synthetic=RoomOptions(num_views=24, supersample=1))
    ingest = memory_artifact("ingest", ingest_stage.run(params, Inputs({}), Context()))
    out = _run(ingest)
    train = ingest.np("train")
    assert out.attrs["registered_views"] == len(train) and out.attrs["unregistered_views"] == []
    assert out.attrs["num_points"] > 500
    assert out.attrs["mean_reprojection_error"] < 1.0
    assert np.median(_track_errors(out, ingest)) < 0.5
    # points sit on the rendered surfaces: their z in the first view of the track matches the depth
    points = _array(out, "points").astype(np.float64)
    first_view = _array(out, "track_view")[_array(out, "track_ptr")[:-1]]
    depth, K, c2w = ingest.np("depth"), ingest.np("K"), ingest.np("c2w")
    rel = []
    for view in np.unique(first_view):
        uv, z = project(points[first_view == view], K[view], c2w[view])
        col = np.clip(np.round(uv[:, 0]).astype(int), 0, depth.shape[2] - 1)
        row = np.clip(np.round(uv[:, 1]).astype(int), 0, depth.shape[1] - 1)
        rel.append(np.abs(z - depth[view, row, col]) / depth[view, row, col])
    assert np.median(np.concatenate(rel)) < 0.03

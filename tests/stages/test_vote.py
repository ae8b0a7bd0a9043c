import dataclasses

import numpy as np

from backends.scoring import classify
from backends.voxels import pack
from pipeline.stage import Context, Inputs, Outputs, memory_artifact
from stages import backproject, vote
from tests.stages._crr_scene import features_artifact, make_scene, onehot_text


def _grid(coords: np.ndarray, feats: np.ndarray, voxel_size: float):
    keys = pack(coords)
    order = np.argsort(keys)
    out = Outputs()
    out.add("voxel_coords", coords[order].astype(np.int32), ("voxel", "xyz"))
    out.add("voxel_keys", keys[order], ("voxel",))
    out.add("voxel_features", feats[order].astype(np.float16), ("voxel", "feat"))
    out.add("voxel_counts", np.ones(len(keys), np.int32), ("voxel",))
    out.attrs.update(voxel_size=voxel_size, origin=[0.0, 0.0, 0.0])
    return memory_artifact("backproject", out)


def _scene_voxels(voxel_size: float, panel_feature: np.ndarray | None):
    """Voxels of the analytic scene's surfaces: wall (x < 0) e0, door (x >= 0) e1, panel given."""
    xs = np.arange(-60, 60)
    wall = np.array([[i, j, int(round(3.0 / voxel_size))] for i in xs for j in xs])
    wall_f = np.where((wall[:, 0] < 0)[:, None], np.eye(8)[0], np.eye(8)[1]).astype(np.float32)
    if panel_feature is None:
        return wall, wall_f
    half = int(round(0.35 / voxel_size))
    panel = np.array([[i, j, int(round(2.0 / voxel_size))] for i in range(-half, half) for j in range(-half, half)])
    return np.concatenate([wall, panel]), np.concatenate([wall_f, np.repeat(panel_feature[None], len(panel), 0)])


def _run(ingest, depth, feats, grid, **kw):
    p = dataclasses.replace(vote.Params(), **kw)
    return vote.run(p, Inputs({"ingest": ingest, "depth": depth, "features": feats, "backproject": grid}), Context())


def test_pixels_take_the_voxel_of_their_own_point_occlusion_is_exact():
    ingest, depth = make_scene(num_views=2)
    text = onehot_text()
    feats = features_artifact(np.tile(np.eye(8, dtype=np.float32)[0], (2, 12, 16, 1)), text, 4)
    # No panel voxels: the wall behind the panel must not show through it.
    coords, f = _scene_voxels(0.05, None)
    out = _run(ingest, depth, feats, _grid(coords, f, 0.05), vote_radius=0)
    gt = ingest.np("labels")
    voted = out.arrays["voted_labels"].data
    assert (voted[gt == 2] == -1).all()
    wall = gt < 2
    assert (voted[wall] == gt[wall]).mean() > 0.97  # only the voxel column at x = 0 may disagree


def test_region_labels_features_and_confidence():
    ingest, depth = make_scene(num_views=2)
    text = onehot_text()
    feats = features_artifact(np.tile(np.eye(8, dtype=np.float32)[0], (2, 12, 16, 1)), text, 4, temperature=0.1)
    panel_f = np.eye(8, dtype=np.float32)[2] + 0.8 * np.eye(8, dtype=np.float32)[0]
    panel_f /= np.linalg.norm(panel_f)
    coords, f = _scene_voxels(0.05, panel_f)
    out = _run(ingest, depth, feats, _grid(coords, f, 0.05), vote_radius=1)
    labels = out.arrays["region_label"].data
    views = out.arrays["region_view"].data
    conf = out.arrays["region_confidence"].data
    assert sorted(labels[views == 0].tolist()) == [0, 1, 2]  # wall, door, painting: one region each
    _, expected = classify(panel_f.astype(np.float16)[None], text, 0.1)
    panel = np.flatnonzero(labels == 2)
    np.testing.assert_allclose(conf[panel], expected[0], atol=1e-3)
    assert expected[0] < 0.9  # the mixed panel feature is less confident than the pure wall
    assert conf[labels == 0].min() > 0.99
    np.testing.assert_allclose(out.arrays["region_features"].data[panel].astype(np.float32), panel_f[None].repeat(2, 0),
                               atol=2e-3)
    rmap = out.arrays["region_map"].data
    gt = ingest.np("labels")
    for r in panel:
        v = views[r]
        iou = ((rmap[v] == r) & (gt[v] == 2)).sum() / ((rmap[v] == r) | (gt[v] == 2)).sum()
        assert iou > 0.9


def test_majority_vote_fills_holes_and_removes_specks():
    lab = np.zeros((9, 9), np.int16)
    lab[:, 5:] = 1
    lab[4, 2] = -1  # a hole: no voxel
    lab[2, 2] = 1  # a speck
    out = vote.majority_vote(lab, 2, 1)
    assert out[4, 2] == 0 and out[2, 2] == 0
    assert (out[:, 6:] == 1).all() and (out[:, :4] == 0).all()
    assert (vote.majority_vote(np.full((3, 3), -1, np.int16), 2, 1) == -1).all()


def test_consistent_views_outvote_a_confused_view():
    """Step b + c: the panel is 'door' in one of three views; after voting every view says painting."""
    ingest, depth = make_scene(num_views=3)
    text = onehot_text()
    gt = ingest.np("labels")
    centre = gt[:, 2::4, 2::4]  # [3, 12, 16] label at each feature pixel's centre
    feats = np.eye(8, dtype=np.float32)[centre]
    feats[1][centre[1] == 2] = np.eye(8, dtype=np.float32)[1]  # view 1 confuses the panel
    fa = features_artifact(feats, text, 4)
    conf = Outputs()
    conf.add("confident", np.ones((3, 12, 16), bool), ("view", "fy", "fx"))
    grid = memory_artifact("backproject", backproject.run(
        dataclasses.replace(backproject.Params(), voxel_size=0.1),
        Inputs({"ingest": ingest, "depth": depth, "features": fa, "confidence": memory_artifact("confidence", conf)}),
        Context()))
    out = _run(ingest, depth, fa, grid)
    voted = out.arrays["voted_labels"].data
    assert (fa.np("labels")[1][centre[1] == 2] == 1).all()
    assert (voted[1][gt[1] == 2] == 2).mean() > 0.9
    assert (voted == gt).mean() > 0.9

import dataclasses

import numpy as np
import pytest

from pipeline.stage import Context, Inputs, Outputs, StageError, memory_artifact
from stages import assign
from protocols.metrics import confusion_matrix, scores_from_confusion
from tests.stages._crr_scene import features_artifact, onehot_text

H, W = 24, 32


def _miou(gt: np.ndarray, pred: np.ndarray, num_classes: int) -> float:
    """What evaluate scores (vocabulary = the ground truth's classes here): assign itself never
    sees the ground truth."""
    return scores_from_confusion(*confusion_matrix(gt, pred, num_classes)).miou


def _raw_up(arts, view: int = 0) -> np.ndarray:
    raw = arts["features"].np("labels")[view]
    return assign.upsample_labels(raw, int(arts["features"].attrs.get("feature_scale", 1)), H, W)


def _ingest(gt: np.ndarray):
    out = Outputs()
    out.add("images", np.zeros((*gt.shape, 3), np.uint8), ("view", "y", "x", "rgb"))
    out.add("labels", gt.astype(np.int16), ("view", "y", "x"))
    out.add("train", np.arange(gt.shape[0]), ("train_view",))
    out.attrs["has_labels"] = True
    return memory_artifact("ingest", out)


def _case():
    """One view: left half region 0 ('wall', confident), right half region 1 ('door', not confident),
    a small region 2 ('painting', confident) in the left half. The truth: the painting is 2 px larger
    than P says, and the door is really a door."""
    gt = np.zeros((1, H, W), np.int16)
    gt[0, :, 16:] = 1
    gt[0, 4:16, 4:14] = 2
    rmap = np.zeros((1, H, W), np.int32)
    rmap[0, :, 16:] = 1
    rmap[0, 6:14, 4:12] = 2
    vote = Outputs()
    vote.add("region_map", rmap, ("view", "y", "x"))
    vote.add("voted_labels", np.array([0, 1, 2], np.int16)[rmap], ("view", "y", "x"))
    vote.add("region_view", np.zeros(3, np.int32), ("region",))
    vote.add("region_label", np.array([0, 1, 2], np.int16), ("region",))
    vote.add("region_confidence", np.array([0.9, 0.3, 0.8], np.float32), ("region",))
    vote.add("region_area", np.array([(rmap == r).sum() for r in range(3)], np.int32), ("region",))
    vote.add("region_features", np.eye(3, 8, dtype=np.float16) * 0.5, ("region", "feat"))
    S = np.zeros((3, H, W), bool)
    S[0, :, :17] = True  # the wall's mask spills one column into the door
    S[1, :, 16:] = True
    S[2, 4:16, 4:14] = True  # the painting's mask is exact: bigger than P
    prompt = Outputs()
    prompt.add("masks", S, ("region", "y", "x"))
    # Raw VLM labels at feature scale 4: all 'door' (wrong on the left) — visible where nothing else is.
    feats = np.zeros((1, 6, 8, 8), np.float32)
    feats[..., 1] = 1
    return gt, {"ingest": _ingest(gt), "features": features_artifact(feats, onehot_text(), 4),
                "vote": memory_artifact("vote", vote), "prompt": memory_artifact("prompt", prompt)}


def _run(arts, **kw):
    return assign.run(dataclasses.replace(assign.Params(), **kw), Inputs(arts), Context())


def test_masks_take_label_and_feature_of_the_best_confident_region():
    gt, arts = _case()
    out = _run(arts)
    Y = out.arrays["labels"].data[0]
    idx = out.arrays["feature_index"].data[0]
    np.testing.assert_array_equal(Y[4:16, 4:14], 2)  # S of the painting, larger than P, wins over the wall
    assert (idx[4:16, 4:14] == 2).all()
    # The door region is below tau2: its own mask is not assigned (its best confident P is the wall,
    # IoU 0), the wall's mask takes the spilled column, the rest falls back to the voted label.
    assert (Y[:, 16] == 0).all() and (Y[:, 17:] == 1).all() and (idx[:, 17:] == 1).all()
    assert out.attrs["num_kept_regions"] == 2 and out.attrs["num_masks_used"] == 2
    assert "miou_2d_raw" not in out.attrs and "miou_2d_crr" not in out.attrs  # evaluate's job
    assert _miou(gt[0], _raw_up(arts), 3) == pytest.approx((0 + 0.5) / 3)  # door IoU = 384/768, others 0
    np.testing.assert_array_equal(out.arrays["features"].data, np.eye(3, 8, dtype=np.float16) * 0.5)
    inter = ((Y == gt[0]) & (gt[0] >= 0))
    assert _miou(gt[0], Y, 3) > 0.9 and inter.mean() > 0.9


def test_fallback_kept_gives_raw_labels_outside_confident_regions():
    _, arts = _case()
    Y = _run(arts, fallback="kept").arrays["labels"].data[0]
    assert (Y[:, 17:] == 1).all()  # raw says door too
    Y = _run(arts, fallback="none").arrays["labels"].data[0]
    assert (Y[:, 17:] == -1).all()


def test_boundary_band_stops_a_mask_swallowing_a_confident_neighbour():
    gt, arts = _case()
    S = arts["prompt"].np("masks").copy()
    S[2] = False
    S[2, 4:20, 4:14] = True  # the painting's mask leaks 4 rows down into the wall
    prompt = Outputs()
    prompt.add("masks", S, ("region", "y", "x"))
    arts["prompt"] = memory_artifact("prompt", prompt)
    Y = _run(arts, min_iou=0.1, boundary_band=3).arrays["labels"].data[0]
    assert (Y[18:20, 4:11] == 0).all()  # > 3 px from any region boundary: stays wall
    Y = _run(arts, min_iou=0.1, boundary_band=0).arrays["labels"].data[0]
    assert (Y[18:20, 4:11] == 2).all()


def test_without_crr_raw_labels_and_features_pass_through():
    gt, arts = _case()
    out = _run(arts, crr=False)
    Y = out.arrays["labels"].data[0]
    assert (Y == 1).all()
    table, idx = out.arrays["features"].data, out.arrays["feature_index"].data[0]
    assert table.shape == (48, 8) and idx[5, 13] == (5 // 4) * 8 + 13 // 4
    np.testing.assert_array_equal(Y, _raw_up(arts))


def test_bad_fallback_is_an_error():
    _, arts = _case()
    with pytest.raises(StageError, match="assign.fallback"):
        _run(arts, fallback="maybe")


def test_the_crr_chain_repairs_simulated_features():
    """Steps a-e on the analytic scene: per-view confusions of the panel are outvoted in 3D."""
    from stages import backproject, confidence, features, prompt, vote
    from tests.stages._crr_scene import make_scene

    ingest, depth = make_scene(num_views=8, height=60, width=80, spacing=0.12)
    arts = {"ingest": ingest, "depth": depth}
    from backends.vlm_simulated import SimulatedVLM

    sim = SimulatedVLM(confusion_prob=0.3, confusion_max_area=0.2, min_object_px=16)
    steps = [(features, dict(feature_scale=2, simulated=sim)),
             (confidence, {}), (backproject, dict(voxel_size=0.15)), (vote, {}), (prompt, {}), (assign, {})]
    for mod, kw in steps:
        name = mod.__name__.split(".")[-1]
        arts[name] = memory_artifact(name, mod.run(dataclasses.replace(mod.Params(), **kw), Inputs(arts), Context()))
    gt = ingest.np("labels")
    scale = int(arts["features"].attrs["feature_scale"])
    raw = np.stack([assign.upsample_labels(r, scale, *gt.shape[1:]) for r in arts["features"].np("labels")])
    a = {"miou_2d_raw": _miou(gt, raw, 3), "miou_2d_crr": _miou(gt, arts["assign"].np("labels"), 3)}
    voted = _miou(gt, arts["vote"].np("voted_labels"), 3)
    # Raw ~0.77; voting in 3D fixes most confusions (~0.86); the prompted masks fix the boundaries (~0.97).
    assert a["miou_2d_raw"] + 0.05 < voted < a["miou_2d_crr"] - 0.05 and a["miou_2d_crr"] > 0.9


def test_match_region_lets_each_confident_region_pick_one_mask():
    gt, arts = _case()
    # A second mask covering the painting and some wall: under 'mask' both masks of the painting take
    # label 2; under 'region' the painting's region picks only its best mask (S[2]), the wall region
    # picks S[0], and the loose mask S[3] is left to the fallback.
    S = np.concatenate([arts["prompt"].np("masks"), np.zeros((1, H, W), bool)])
    S[3, 3:17, 3:15] = True  # IoU 0.38 with the painting's P, 0.27 with the wall's
    prompt = Outputs()
    prompt.add("masks", S, ("region", "y", "x"))
    vote = arts["vote"]
    v = Outputs()
    for name in ("region_map", "voted_labels"):
        v.add(name, vote.np(name), ("view", "y", "x"))
    v.add("region_view", np.zeros(4, np.int32), ("region",))
    v.add("region_label", np.array([0, 1, 2, 2], np.int16), ("region",))
    v.add("region_confidence", np.array([0.9, 0.3, 0.8, 0.1], np.float32), ("region",))
    v.add("region_area", np.append(vote.np("region_area"), 0).astype(np.int32), ("region",))
    v.add("region_features", np.eye(4, 8, dtype=np.float16) * 0.5, ("region", "feat"))
    arts["prompt"], arts["vote"] = memory_artifact("prompt", prompt), memory_artifact("vote", v)
    by_mask = _run(arts, min_iou=0.3, boundary_band=0, match="mask")
    by_region = _run(arts, min_iou=0.3, boundary_band=0, match="region")
    assert by_mask.attrs["num_masks_used"] == 3 and by_region.attrs["num_masks_used"] == 2
    Ym, Yr = by_mask.arrays["labels"].data[0], by_region.arrays["labels"].data[0]
    assert (Ym[3, 3:15] == 2).all()  # the loose mask painted its rim with the painting's label
    assert (Yr[3, 3:15] == 0).all()  # voted wall there
    np.testing.assert_array_equal(Yr[4:16, 4:14], 2)
    with pytest.raises(StageError, match="assign.match"):
        _run(arts, match="both")

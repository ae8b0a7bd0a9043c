import json
import math

import numpy as np
import pytest

from pipeline.stage import Context, Inputs, StageError
from stages import evaluate
from tests.stages import _eval_scene as scene


def run(params=evaluate.Params(), **kw):
    return evaluate.run(params, scene.inputs(**kw), Context())


def expected_scores():
    """Per-class IoU / accuracy computed independently from pixel sets."""
    gt = scene.gt_labels()[scene.TEST]
    pred = scene.predicted_labels()
    labelled = gt >= 0
    ious, accs = [], []
    for c in range(3):
        g, p = (gt == c) & labelled, (pred == c) & labelled
        ious.append((g & p).sum() / (g | p).sum())
        accs.append((g & p).sum() / g.sum())
    return np.array(ious), np.array(accs)


def test_metrics_json_has_exactly_the_design_keys_and_exact_values():
    out = run()
    metrics = json.loads(out.files["metrics.json"])
    assert set(metrics) == {"miou", "macc", "psnr", "miou_2d_raw", "miou_2d_crr", "timings_s",
                            "num_gaussians", "latent_dim", "class_iou", "loc_acc", "relevancy_miou",
                            "class_relevancy_iou"}
    ious, accs = expected_scores()
    # chair: 240 GT px, 40 lost to wall, 20 floor px gained -> 200 / 260
    assert ious[2] == pytest.approx(200 / 260)
    assert metrics["miou"] == pytest.approx(ious.mean())
    assert metrics["macc"] == pytest.approx(accs.mean())
    assert metrics["class_iou"] == pytest.approx(dict(zip(scene.CLASSES, ious)))
    assert 60.0 < metrics["psnr"] < 70.0  # (~28 dB + 100 dB cap) / 2; exact in test_psnr_per_view
    raw_up = np.repeat(np.repeat(scene.raw_labels(), 2, axis=1), 2, axis=2)
    assert metrics["miou_2d_raw"] == pytest.approx(_train_miou(raw_up))
    assert metrics["miou_2d_crr"] == pytest.approx(_train_miou(scene.crr_labels()))
    assert 0.3 < metrics["miou_2d_raw"] < metrics["miou_2d_crr"] < 1.0
    assert metrics["num_gaussians"] == 50 and metrics["latent_dim"] == 6
    assert metrics["timings_s"] == {"ingest": 0.5, "features": 1.25, "assign": 2.0, "splat_rgb": 10.0,
                                    "splat_semantic": 4.0, "autoencoder": 3.0, "render": 0.75}
    for k in ("miou", "macc", "miou_2d_raw", "miou_2d_crr"):
        assert 0.0 <= metrics[k] <= 1.0


def _train_miou(pred: np.ndarray) -> float:
    gt = scene.gt_labels()[scene.TRAIN]
    pred = pred[scene.TRAIN]
    ious = []
    for c in range(3):
        g, p = (gt == c), (pred == c) & (gt >= 0)
        ious.append((g & p).sum() / (g | p).sum())
    return float(np.mean(ious))


def test_train_view_miou_matches_vocabulary_to_ground_truth_by_name():
    """A vocabulary in another order (with a class the scene lacks) scores the same labels the same."""
    from pipeline.stage import Inputs, Outputs, memory_artifact

    arts = scene.upstream()
    base = json.loads(evaluate.run(evaluate.Params(), scene.inputs(), Context()).files["metrics.json"])
    order = ["sofa", "chair", "wall", "floor"]  # vocabulary index -> name
    to_vocab = np.array([order.index(n) for n in scene.CLASSES])
    for stage in ("features", "assign"):
        old = arts[stage]
        out = Outputs()
        for name in old.names():
            data = old.np(name)
            if name == "labels":
                data = np.where(data >= 0, to_vocab[np.maximum(data, 0)], -1).astype(np.int16)
            elif name == "class_names":
                data = np.asarray(order, dtype=object)
            elif name == "text_embeddings":
                data = np.eye(4, 8, dtype=np.float32)
            out.add(name, data, old[name].dims if hasattr(old[name], "dims") else ("i",) * data.ndim)
        out.attrs.update({k: v for k, v in old.attrs.items() if k not in ("stage", "key")})
        arts[stage] = memory_artifact(stage, out)
    # render's labels stay in the ground truth's order: re-map them too
    old = arts["render"]
    out = Outputs()
    out.add("labels", to_vocab[np.maximum(old.np("labels"), 0)].astype(np.int16), ("test_view", "y", "x"))
    out.add("rgb", old.np("rgb"), ("test_view", "y", "x", "rgb"))
    rel = np.zeros((old.np("relevancy").shape[0], len(order), *old.np("relevancy").shape[2:]), np.float16)
    rel[:, to_vocab] = old.np("relevancy")  # one map per vocabulary class; "sofa" lights nothing
    out.add("relevancy", rel, ("test_view", "class", "y", "x"))
    out.attrs.update(render_ms=3.5, duration_s=0.75)
    arts["render"] = memory_artifact("render", out)
    got = json.loads(evaluate.run(evaluate.Params(), Inputs(arts), Context()).files["metrics.json"])
    for k in ("miou", "miou_2d_raw", "miou_2d_crr", "loc_acc", "relevancy_miou"):
        assert got[k] == pytest.approx(base[k]), k


def test_psnr_per_view():
    out = run()
    imgs = scene.images()[scene.TEST].astype(np.float64)
    shifted = np.clip(imgs[0] + 10, 0, 255)
    expect = 10 * math.log10(255**2 / np.mean((shifted - imgs[0]) ** 2))
    np.testing.assert_allclose(out.arrays["view_psnr"].data, [expect, 100.0], rtol=1e-5)
    assert json.loads(out.files["metrics.json"])["psnr"] == pytest.approx((expect + 100.0) / 2)


def test_confusion_array_ignores_unlabelled_pixels():
    out = run()
    conf = out.arrays["confusion"].data
    assert conf.sum() == (scene.gt_labels()[scene.TEST] >= 0).sum()
    assert conf[2, 0] == 40 and conf[1, 2] == 20


def test_scene_without_labels_leaves_label_metrics_absent_and_says_why():
    out = run(has_labels=False)
    metrics = json.loads(out.files["metrics.json"])
    for k in ("miou", "macc", "class_iou", "miou_2d_raw", "miou_2d_crr"):
        assert k not in metrics
        assert k in out.attrs["metrics_absent"]
    assert "psnr" in metrics and "confusion" not in out.arrays


def test_psnr_from_splat_rgb_and_bad_param():
    out = run(evaluate.Params(psnr_source="splat_rgb"))
    assert json.loads(out.files["metrics.json"])["psnr"] == 27.5
    with pytest.raises(StageError, match="evaluate.psnr_source"):
        run(evaluate.Params(psnr_source="nope"))


def test_prediction_vocabulary_is_matched_to_gt_by_name():
    arts = scene.upstream()
    from pipeline.stage import ArtifactView
    feats = arts["features"]
    names = np.asarray(["floor", "wall", "chair"], dtype=object)
    arrays = {n: feats[n] for n in feats.names()}
    arrays["class_names"] = names
    arts["features"] = ArtifactView("features", "m", arrays, feats.attrs)
    out = evaluate.run(evaluate.Params(), Inputs(arts), Context())
    # render's label 0 now means "floor": wall and floor swap, so both score 0
    iou = json.loads(out.files["metrics.json"])["class_iou"]
    assert iou["wall"] == 0.0 and iou["floor"] == 0.0


def test_mismatched_view_count_is_an_error():
    arts = scene.upstream()
    from pipeline.stage import ArtifactView
    r = arts["render"]
    arrays = {n: r[n] for n in r.names()}
    arrays["labels"] = arrays["labels"][:1]
    arts["render"] = ArtifactView("render", "m", arrays, r.attrs)
    with pytest.raises(StageError, match="render.labels"):
        evaluate.run(evaluate.Params(), Inputs(arts), Context())


def test_relevancy_metrics_localise_and_threshold_against_the_ground_truth():
    """The fake relevancy is 0.9 where a class is predicted, else 0.1: above 0.5 it is the predicted
    mask, so its IoU is the label IoU; unfiltered, each map peaks at its first predicted pixel in
    raster order, which for "floor" is in the unlabelled band (predicted floor there): a miss."""
    from stages import evaluate as ev

    metrics = json.loads(run(ev.Params(loc_filter=0.0)).files["metrics.json"])
    ious, _ = expected_scores()
    assert metrics["relevancy_miou"] == pytest.approx(ious.mean())
    assert metrics["class_relevancy_iou"] == pytest.approx(dict(zip(scene.CLASSES, ious)))
    assert metrics["loc_acc"] == pytest.approx(4 / 6)
    assert json.loads(run(ev.Params(relevancy_threshold=0.95)).files["metrics.json"])["relevancy_miou"] == 0.0


def test_localisation_filter_scales_with_the_view_so_a_small_object_keeps_its_peak():
    """A 6x6 object at relevancy 0.9 beside a 50x50 patch of wall at 0.6 in a 120x160 view: the
    field's 30 px box at LERF-OVS's size is 4 px here and peaks on the object (a hit); an unscaled
    30 px box averages the object away and peaks on the patch (a miss)."""
    from stages import evaluate as ev

    assert ev.filter_side(ev.LERF_FILTER_FRACTION, (120, 160)) == 4
    assert ev.filter_side(ev.LERF_FILTER_FRACTION, (832, 1264)) == 30
    assert ev.filter_side(0.0, (120, 160)) == 1
    labels = np.zeros((1, 120, 160), np.int16)  # wall
    labels[0, 20:26, 30:36] = 1  # lamp
    rel = np.full((1, 2, 120, 160), 0.05, np.float32)
    rel[0, 1, 20:26, 30:36] = 0.9
    rel[0, 1, 60:110, 90:140] = 0.6
    ingest, render = {"test": np.array([0]), "labels": labels}, {"relevancy": rel}
    names = ["wall", "lamp"]

    def lamp_hit(fraction):
        return ev.relevancy_scores(ingest, render, names, names, 0.5, fraction)["class_loc_acc"]["lamp"]

    assert lamp_hit(ev.LERF_FILTER_FRACTION) == 1.0
    assert lamp_hit(30 / math.sqrt(120 * 160)) == 0.0

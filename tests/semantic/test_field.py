import numpy as np
import pytest
import torch

import semantic.rendering as rendering
from semantic.field import TrainView, field_loss, fit_field, nearest_point_init
from semantic.rendering import Camera, Geometry, render_channels
from semantic.toy import two_class_scene


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(autouse=True)
def dense_reference_renderer(monkeypatch):
    monkeypatch.setattr(rendering, "RENDER_BACKEND", "reference")


def test_nearest_point_init_skips_unobserved_points():
    points = np.array([[0, 0, 0], [1, 0, 0], [0.1, 0, 0]], float)
    values = np.array([[1.0], [2.0], [3.0]], np.float32)
    means = np.array([[0.02, 0, 0], [0.9, 0, 0]])
    assert nearest_point_init(means, points, values).ravel().tolist() == [1.0, 2.0]
    usable = np.array([False, True, True])
    assert nearest_point_init(means, points, values, usable).ravel().tolist() == [3.0, 2.0]


def test_field_loss_ignores_unlabelled_pixels_and_missing_targets():
    text = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    rendered = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])  # [1, 2, 2]
    labels = torch.tensor([[0, -1]])
    target = torch.tensor([[[1.0, 0.0], [5.0, 5.0]]])
    total, ce, l2 = field_loss(rendered, labels, target, torch.tensor([[True, False]]), text, 0.1, 1.0, 1.0)
    expected_ce = -torch.log_softmax(torch.tensor([10.0, 0.0]), 0)[0]
    assert ce.item() == pytest.approx(expected_ce.item(), rel=1e-5)
    assert l2.item() == pytest.approx(0.0, abs=1e-7)
    assert total.item() == pytest.approx(ce.item() + l2.item())


def test_two_class_field_from_an_uninformative_start_renders_the_right_labels():
    s = two_class_scene(feature_dim=8)
    ingest, assign, rgb = s["ingest"], s["assign"], s["splat_rgb"]
    raw = {n: torch.as_tensor(rgb.np(n)) for n in ("means", "log_scales", "quats", "opacity_logits", "sh")}
    text = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # T_z of the two classes
    table = text.clone()  # g(F2D_crr) of the CRR feature rows 0, 1
    train, test = ingest.np("train").tolist(), ingest.np("test").tolist()
    views = [TrainView(Camera.from_ingest(ingest, v), torch.as_tensor(assign.np("labels")[v].astype(np.int64)),
                       torch.as_tensor(assign.np("feature_index")[v].astype(np.int64))) for v in train]
    init = torch.full((raw["means"].shape[0], 3), 0.0) + torch.tensor([0.0, 0.0, 1.0])  # all "neither" class
    res = fit_field(raw, init, views, table, text, iterations=80, lr=0.05, seed=0)
    assert res.loss[-1] < 0.3 * res.loss[0]
    geom = Geometry.from_raw(raw["means"], raw["log_scales"], raw["quats"], raw["opacity_logits"])
    for v in test:
        with torch.no_grad():
            F = render_channels(geom, res.values, Camera.from_ingest(ingest, v))
        pred = (F @ text.T).argmax(-1).numpy()
        gt = ingest.np("labels")[v]
        assert (pred[gt >= 0] == gt[gt >= 0]).mean() > 0.95


def test_consensus_labels_outvote_one_wrong_view():
    """Swap the two classes in one of four train views: the multi-view vote restores them there."""
    from semantic.field import TrainView, consensus_labels
    from semantic.rendering import Camera, Geometry
    from semantic.toy import gaussian_classes, two_class_scene

    s = two_class_scene(feature_dim=8)
    ingest, rgb = s["ingest"], s["splat_rgb"]
    geom = Geometry.from_raw(*(torch.as_tensor(rgb.np(n)) for n in ("means", "log_scales", "quats", "opacity_logits")))
    train = ingest.np("train").tolist()
    gt = {v: torch.as_tensor(ingest.np("labels")[v].astype(np.int64)) for v in train}
    wrong = gt[train[0]].clone()
    wrong[gt[train[0]] >= 0] = 1 - wrong[gt[train[0]] >= 0]
    views = [TrainView(Camera.from_ingest(ingest, v), wrong if v == train[0] else gt[v], gt[v]) for v in train]
    maps, per_gaussian = consensus_labels(geom, views, 2)
    seen = per_gaussian >= 0
    assert seen.float().mean() > 0.5
    assert (per_gaussian[seen].numpy() == gaussian_classes(s)[seen.numpy()]).mean() > 0.97
    for v, m in zip(train, maps):
        labelled = gt[v] >= 0
        assert (m[labelled] == gt[v][labelled]).float().mean() > 0.95  # the swapped view included
        assert (m[~labelled] == -1).float().mean() > 0.9  # empty pixels stay unlabelled

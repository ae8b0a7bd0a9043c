import cv2
import numpy as np
import pytest

from pipeline.stage import StageError
from protocols.ovs3d import evaluate_ovs3d, read_ovs3d_segmentations


def make_scene(root):
    seg = root / "segmentations"
    (seg / "00").mkdir(parents=True)
    (seg / "07").mkdir()
    (seg / "classes.txt").write_text("banana\nplate\n\n")
    banana = np.zeros((4, 6), np.uint8)
    banana[:, :2] = 255
    plate = np.zeros((4, 6), np.uint8)
    plate[:, 2:4] = 255
    cv2.imwrite(str(seg / "00" / "banana.png"), banana)
    cv2.imwrite(str(seg / "00" / "plate.png"), plate)
    cv2.imwrite(str(seg / "07" / "plate.png"), np.stack([plate] * 3, -1))  # RGB masks occur too
    return root


def test_reads_label_maps_with_unlabelled_background(tmp_path):
    gt = read_ovs3d_segmentations(make_scene(tmp_path))
    assert gt.classes == ["banana", "plate"]
    assert sorted(gt.labels) == ["00", "07"]
    np.testing.assert_array_equal(gt.labels["00"][0], [0, 0, 1, 1, -1, -1])
    np.testing.assert_array_equal(gt.labels["07"][0], [-1, -1, 1, 1, -1, -1])


def test_scores_from_argmax_of_scores_and_from_labels(tmp_path):
    gt = read_ovs3d_segmentations(make_scene(tmp_path))
    # view 00: one banana column predicted plate; view 07: perfect
    pred00 = np.zeros((4, 6), np.int64)
    pred00[:, 1:] = 1
    scores07 = np.zeros((2, 4, 6))
    scores07[1] = 1.0
    s = evaluate_ovs3d(gt, {"00": pred00, "07": scores07})
    # banana: TP 4, FN 4, FP 0 -> 0.5; plate: TP 16, FP 4 -> 0.8
    assert s.class_iou[0] == pytest.approx(0.5)
    assert s.class_iou[1] == pytest.approx(0.8)
    assert s.miou == pytest.approx(0.65)
    assert s.macc == pytest.approx((0.5 + 1.0) / 2)


def test_prediction_at_lower_resolution_resizes_gt(tmp_path):
    gt = read_ovs3d_segmentations(make_scene(tmp_path))
    pred = {"00": np.array([[0, 1, -1]] * 2), "07": np.array([[0, 1, 1]] * 2)}
    s = evaluate_ovs3d(gt, pred)
    assert s.class_iou[0] == pytest.approx(1.0)


def test_missing_view_is_an_error(tmp_path):
    gt = read_ovs3d_segmentations(make_scene(tmp_path))
    with pytest.raises(StageError, match="no prediction for annotated view '07'"):
        evaluate_ovs3d(gt, {"00": np.zeros((4, 6), int)})

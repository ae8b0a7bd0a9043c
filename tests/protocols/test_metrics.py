import math

import numpy as np
import pytest

from protocols.metrics import confusion_matrix, mean_psnr, psnr, scores_from_confusion, segmentation_scores


def test_known_confusion_gives_exact_iou_and_accuracy():
    # 3 classes; class 2 never occurs in GT, so it must not enter the means
    gt = np.array([0, 0, 0, 0, 1, 1, -1, -1])
    pred = np.array([0, 0, 1, 2, 1, 0, 2, 0])  # the -1 pixels must be ignored whatever they predict
    conf, missed = confusion_matrix(gt, pred, 3)
    np.testing.assert_array_equal(conf, [[2, 1, 1], [1, 1, 0], [0, 0, 0]])
    np.testing.assert_array_equal(missed, [0, 0, 0])
    s = scores_from_confusion(conf, missed)
    # class 0: TP 2, FN 2, FP 1 -> 2/5 ; class 1: TP 1, FN 1, FP 1 -> 1/3
    assert s.class_iou[0] == pytest.approx(0.4)
    assert s.class_iou[1] == pytest.approx(1 / 3)
    assert math.isnan(s.class_iou[2]) and not s.present[2]
    assert s.miou == pytest.approx((0.4 + 1 / 3) / 2)
    assert s.macc == pytest.approx((0.5 + 0.5) / 2)
    assert s.pixel_acc == pytest.approx(3 / 6)


def test_unpredicted_pixels_are_misses_of_their_class():
    gt = np.array([0, 0, 1, 1])
    pred = np.array([0, -1, 1, 1])
    s = segmentation_scores(gt, pred, 2)
    assert s.class_iou[0] == pytest.approx(0.5)
    assert s.class_acc[0] == pytest.approx(0.5)
    assert s.class_iou[1] == pytest.approx(1.0)


def test_gt_outside_vocabulary_is_ignored():
    s = segmentation_scores(np.array([5, 0]), np.array([0, 0]), 2)
    assert s.class_iou[0] == pytest.approx(1.0)


def test_psnr_exact_value_and_mean_over_views():
    a = np.zeros((2, 4, 4, 3), np.uint8)
    b = a.copy()
    b[0] += 10  # mse 100 -> 10 log10(255^2 / 100)
    b[1] += 20  # mse 400
    expect0 = 10 * math.log10(255**2 / 100)
    expect1 = 10 * math.log10(255**2 / 400)
    assert psnr(a[0], b[0]) == pytest.approx(expect0)
    assert mean_psnr(a, b) == pytest.approx((expect0 + expect1) / 2)
    assert psnr(a[0], a[0]) == math.inf

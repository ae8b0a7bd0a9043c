import json

import cv2
import numpy as np
import pytest

from backends.prompters.grabcut import GrabCutPrompter
from backends.prompters.sam import SamPrompter
from pipeline.stage import StageError
from tests.backends._tiny_models import tiny_sam


def _disk_image(seed=0):
    rng = np.random.default_rng(seed)
    img = np.clip(rng.normal(0, 12, (60, 80, 3)) + [40, 150, 60], 0, 255).astype(np.uint8)
    mask = np.zeros((60, 80), np.uint8)
    cv2.circle(mask, (42, 28), 14, 1, -1)
    img[mask > 0] = np.clip(rng.normal(0, 12, (int(mask.sum()), 3)) + [200, 60, 40], 0, 255).astype(np.uint8)
    return img, mask > 0


def test_grabcut_cuts_the_object_out_of_its_box():
    img, gt = _disk_image()
    ys, xs = np.nonzero(gt)
    box = np.array([[xs.min() - 3, ys.min() - 3, xs.max() + 4, ys.max() + 4]])
    m = GrabCutPrompter().segment(img, box)[0]
    iou = (m & gt).sum() / (m | gt).sum()
    box_iou = gt.sum() / ((box[0, 2] - box[0, 0]) * (box[0, 3] - box[0, 1]))
    assert iou > 0.9 and iou > box_iou + 0.15
    assert not m[:, : xs.min() - 3].any()  # nothing outside the box


def test_grabcut_box_filling_the_image_and_tiny_boxes():
    img, gt = _disk_image()
    m = GrabCutPrompter().segment(img, np.array([[0, 0, 80, 60], [10, 10, 11, 12]]))
    assert m.shape == (2, 60, 80)
    assert m[1].sum() == 2  # a box too small to model is its own mask


def test_sam_runs_a_tiny_random_checkpoint(tmp_path):
    ckpt = tiny_sam(tmp_path / "sam")
    img, _ = _disk_image()
    masks = SamPrompter(str(ckpt)).segment(img, np.array([[5, 5, 40, 30], [20, 10, 70, 55], [0, 0, 80, 60]]))
    assert masks.shape == (3, 60, 80) and masks.dtype == bool
    assert 0 < masks.mean() < 1  # real decoder output at image size, not a constant


def test_sam_missing_or_foreign_checkpoint(tmp_path):
    with pytest.raises(StageError, match="prompt.checkpoint"):
        SamPrompter(str(tmp_path / "missing"))
    (tmp_path / "clip").mkdir()
    (tmp_path / "clip" / "config.json").write_text(json.dumps({"model_type": "clip"}))
    with pytest.raises(StageError, match="prompt.checkpoint.*'clip' model; expected a 'sam'"):
        SamPrompter(str(tmp_path / "clip"))


def test_grabcut_on_real_lego_views(shared_data):
    from bench.crr import lego_grabcut_ious

    ious = lego_grabcut_ious(shared_data / "lego", num_views=3)
    assert len(ious) == 3 and np.median(ious) > 0.85

import json

import numpy as np
import pytest

from pipeline.stage import StageError
from protocols.lerf import (CANONICAL_NEGATIVES, evaluate_lerf, localize, majority_smooth, mean_filter,
                            query_mask, read_lerf_labels, relevancy, relevancy_from_similarity)

H, W = 80, 120


def write_frame(folder, number, objects):
    data = {"info": {"name": f"frame_{number:05d}.jpg", "width": W, "height": H}, "objects": objects}
    (folder / f"frame_{number:05d}.json").write_text(json.dumps(data))


def rect(x0, y0, x1, y1):
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


@pytest.fixture
def labels(tmp_path):
    write_frame(tmp_path, 1, [
        {"category": "cup", "bbox": [10, 10, 40, 30], "segmentation": rect(10, 10, 40, 30)},
        {"category": "cup", "bbox": [80, 50, 110, 70], "segmentation": rect(80, 50, 110, 70)},
        {"category": "plate", "bbox": [60, 5, 90, 25], "segmentation": rect(60, 5, 90, 25)},
    ])
    write_frame(tmp_path, 3, [{"category": "plate", "bbox": [0, 40, 30, 79], "segmentation": rect(0, 40, 30, 79)}])
    return read_lerf_labels(tmp_path)


def blob(cx, cy, sigma=6.0):
    y, x = np.mgrid[0:H, 0:W]
    return np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma**2))


def test_reads_published_format(labels):
    assert [f.index for f in labels] == [0, 2]  # frame_00001 is view 0
    cup = labels[0].labels["cup"]
    assert cup.boxes.shape == (2, 4)  # two objects of one category: both boxes kept
    assert cup.mask[20, 25] and cup.mask[60, 95] and not cup.mask[50, 50]
    assert cup.mask.sum() == 31 * 21 * 2  # polygons are filled inclusively


def test_relevancy_is_min_over_negatives_of_pairwise_softmax():
    pos = np.array([0.5])
    neg = np.array([[0.2, 0.4, 0.1, 0.3]])
    expect = np.exp(10 * 0.5) / (np.exp(10 * 0.5) + np.exp(10 * 0.4))  # the hardest negative 0.4
    assert relevancy_from_similarity(pos, neg)[0] == pytest.approx(expect)
    emb = np.array([[1.0, 0.0], [0.0, 1.0]])
    r = relevancy(emb, np.array([1.0, 0.0]), np.array([[0.0, 1.0]] * len(CANONICAL_NEGATIVES)))
    assert r[0] == pytest.approx(1 / (1 + np.exp(-10)))
    assert r[1] == pytest.approx(1 / (1 + np.exp(10)))


def test_argmax_inside_box_hits_outside_misses(labels):
    maps = {
        0: {"cup": blob(95, 60), "plate": blob(20, 60)},  # cup: in its 2nd box; plate: outside its box
        2: {"plate": blob(15, 60)},  # inside
    }
    result = evaluate_lerf(labels, maps)
    hits = {(q.frame, q.label): q.hit for q in result.queries}
    assert hits == {("frame_00001.jpg", "cup"): True, ("frame_00001.jpg", "plate"): False,
                    ("frame_00003.jpg", "plate"): True}
    assert result.localization_accuracy == pytest.approx(2 / 3)


def test_mean_filter_suppresses_a_single_hot_pixel():
    rel = 0.5 * blob(95, 60, sigma=8.0)
    rel[5, 5] = 1.0  # a lone spike beats the blob unfiltered, but not after a 30x30 mean
    assert np.unravel_index(np.argmax(rel), rel.shape) == (5, 5)
    x, y = localize(rel)[0]
    assert abs(x - 95) <= 1 and abs(y - 60) <= 1
    assert mean_filter(np.ones((40, 40)))[20, 20] == pytest.approx(1.0)


def test_best_level_is_the_one_with_highest_filtered_peak():
    levels = np.stack([0.3 * blob(20, 20), 0.9 * blob(100, 60)])
    x, y = localize(levels)[0]
    assert abs(x - 100) <= 1 and abs(y - 60) <= 1


def test_query_mask_iou_of_a_box_shaped_relevancy(labels):
    rel = np.zeros((H, W))
    rel[40:80, 0:31] = 1.0  # exactly the plate of frame 3
    mask = query_mask(rel)
    gt = labels[1].labels["plate"].mask
    iou = np.logical_and(mask, gt).sum() / np.logical_or(mask, gt).sum()
    assert 0.8 < iou < 1.0  # the 30x30 blur shrinks the thresholded region at its edges
    result = evaluate_lerf(labels[1:], {2: {"plate": rel}})
    assert result.miou == pytest.approx(iou)


def test_majority_smooth_removes_isolated_pixels_and_keeps_blocks():
    m = np.zeros((20, 20), bool)
    m[3, 3] = True
    m[10:18, 10:18] = True
    s = majority_smooth(m)
    assert not s[3, 3] and s[13, 13]


def test_missing_map_and_bad_file_are_clear_errors(labels, tmp_path):
    with pytest.raises(StageError, match="no relevancy map"):
        evaluate_lerf(labels, {0: {}})
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "frame_00001.json").write_text(json.dumps({"objects": []}))
    with pytest.raises(StageError, match="info"):
        read_lerf_labels(bad)

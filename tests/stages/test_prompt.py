import dataclasses

import numpy as np
import pytest

from pipeline.stage import Context, Inputs, Outputs, StageError, memory_artifact
from stages import prompt
from tests.stages._crr_scene import make_scene


def _vote_from_labels(labels: np.ndarray, views: list[int]):
    """A vote artifact whose regions are the connected label areas (one per class here)."""
    N, H, W = labels.shape
    rmap = np.full((N, H, W), -1, np.int32)
    reg_view, reg_label = [], []
    for v in views:
        for c in np.unique(labels[v]):
            rmap[v][labels[v] == c] = len(reg_view)
            reg_view.append(v)
            reg_label.append(c)
    out = Outputs()
    out.add("region_map", rmap, ("view", "y", "x"))
    out.add("region_view", np.asarray(reg_view, np.int32), ("region",))
    out.add("region_label", np.asarray(reg_label, np.int16), ("region",))
    return memory_artifact("vote", out)


def test_boxes_are_grown_by_the_margin_and_clipped():
    rmap = np.full((20, 30), -1, np.int32)
    rmap[5:15, 10:20] = 7  # 10 x 10 region
    rmap[0:4, 0:30] = 8  # touches the border
    boxes = prompt.region_boxes(rmap, 7, 2, margin=0.2)
    np.testing.assert_array_equal(boxes, [[8, 3, 22, 17], [0, 0, 30, 5]])


def test_disabled_gives_the_regions_themselves():
    ingest, _ = make_scene(num_views=2)
    vote = _vote_from_labels(ingest.np("labels"), [0, 1])
    p = dataclasses.replace(prompt.Params(), enabled=False)
    out = prompt.run(p, Inputs({"ingest": ingest, "vote": vote}), Context())
    masks = memory_artifact("prompt", out).np("masks")
    rmap = vote.np("region_map")
    for r, v in enumerate(vote.np("region_view")):
        np.testing.assert_array_equal(masks[r], rmap[v] == r)
    assert out.attrs["backend"] == "none"


@pytest.mark.parametrize("hint", [True, False])
def test_grabcut_recovers_the_panel_from_a_rough_region(hint):
    ingest, _ = make_scene(num_views=1, height=60, width=80)
    gt = ingest.np("labels")
    rough = gt.copy()
    # The region P of the panel is off by two pixels (shifted right, cut at the top); the grown box
    # still holds the whole panel.
    panel = gt[0] == 2
    rough[0][panel] = 0
    shifted = np.roll(panel, 2, axis=1)
    shifted[: np.flatnonzero(panel.any(1))[0] + 2] = False
    rough[0][shifted] = 2
    vote = _vote_from_labels(rough, [0])
    p = dataclasses.replace(prompt.Params(), mask_hint=hint, margin=0.2)
    masks = memory_artifact("prompt", prompt.run(p, Inputs({"ingest": ingest, "vote": vote}), Context())).np("masks")
    r = int(np.flatnonzero(vote.np("region_label") == 2)[0])
    iou_p = (shifted & panel).sum() / (shifted | panel).sum()
    iou_s = (masks[r] & panel).sum() / (masks[r] | panel).sum()
    assert iou_s > 0.9 and iou_s > iou_p + 0.1


def test_regions_with_huge_boxes_keep_their_region():
    ingest, _ = make_scene(num_views=1, height=60, width=80)
    vote = _vote_from_labels(ingest.np("labels"), [0])
    out = prompt.run(prompt.Params(), Inputs({"ingest": ingest, "vote": vote}), Context())
    masks = memory_artifact("prompt", out).np("masks")
    rmap = vote.np("region_map")[0]
    for r, c in enumerate(vote.np("region_label")):
        if c < 2:  # wall and door boxes span more than a quarter of the image: S = P
            np.testing.assert_array_equal(masks[r], rmap == r)


def test_sam_without_checkpoint_names_the_key():
    ingest, _ = make_scene(num_views=1)
    vote = _vote_from_labels(ingest.np("labels"), [0])
    p = dataclasses.replace(prompt.Params(), backend="sam")
    with pytest.raises(StageError, match="prompt.checkpoint"):
        prompt.run(p, Inputs({"ingest": ingest, "vote": vote}), Context())

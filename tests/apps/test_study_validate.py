"""The rule `python -m apps.study validate` decides each default by (apps/study.py `decide`)."""

from apps.study import PAPER, _knob_default, decide, validation_markdown


def test_paper_value_wins_unless_the_departure_beats_it():
    # departure (default min_iou 0.5) minus paper (0.0) = -(paper minus default)
    clear_gain = {"a": {"0.0": [-0.05, -0.04, -0.06, -0.05]}, "b": {"0.0": [0.01, -0.01, 0.0, 0.005]}}
    assert decide("assign.min_iou", clear_gain).startswith("keep 0.5")
    noise = {"a": {"0.0": [0.02, -0.03, 0.01, -0.01]}}
    assert decide("assign.min_iou", noise) == "use paper 0.0 (departure 0.5 does not beat it)"
    worse_elsewhere = dict(clear_gain, b={"0.0": [0.05, 0.04, 0.06, 0.05]})
    assert decide("assign.min_iou", worse_elsewhere).startswith("use paper")


def test_a_knob_the_paper_does_not_set_changes_only_for_a_clear_gain():
    assert "voxel_size" not in PAPER and _knob_default("backproject.voxel_size") == "0.12"
    gain = {"a": {"0.24": [0.03, 0.04, 0.05, 0.04], "0.06": [0.01, -0.02, 0.0, 0.01]}}
    assert decide("backproject.voxel_size", gain) == "change to 0.24"
    assert decide("backproject.voxel_size", {"a": {"0.24": [0.03, -0.04, 0.05, -0.04]}}).startswith("keep 0.12")


def test_markdown_has_means_intervals_and_verdicts():
    res = {"c": {"config": "configs/x.yaml", "layout": "family", "evaluate": {}, "assign": {
        "defaults": {"100": {"miou_2d_crr": 0.5, "miou_2d_raw": 0.3}, "101": {"miou_2d_crr": 0.6, "miou_2d_raw": 0.4}},
        "confidence.tau1=0.6": {"100": {"miou_2d_crr": 0.52}, "101": {"miou_2d_crr": 0.63}}}}}
    md = validation_markdown(res, [100, 101], 1.0)
    assert "| defaults |  | 0.550 [" in md and "+0.025 [" in md and "0.520, 0.630" in md
    assert "| `confidence.tau1` | 0.45 | 0.45 | 0.6: +0.025 [" in md and "| keep 0.45 (paper" in md

import dataclasses

import numpy as np
import pytest

from backends.scoring import classify
from backends.vlm_simulated_v2 import (SCANNET20, ScenePlan, SimulatedVLMv2, fill_unlabelled, margin_temperature,
                                       simulate_view_v2, vocabulary)

OFF = dict(consistent_confusion=False, patch_stride=0, modality_gap=False, absorb_small=False, per_view_weight=0.0,
           noise_std=0.0)


def _text(k: int, d: int = 32, seed: int = 0) -> np.ndarray:
    t = np.random.default_rng(seed).standard_normal((k, d)).astype(np.float32)
    t[1] = t[0] + 0.3 * t[1]  # class 1 is class 0's nearest neighbour
    return t / np.linalg.norm(t, axis=1, keepdims=True)


def _labels(h: int = 48, w: int = 64) -> np.ndarray:
    lab = np.zeros((h, w), np.int64)  # class 0 background
    lab[10:40, 8:40] = 2
    lab[20:30, 45:60] = 3
    lab[30:46, 44:47] = 4  # a thin object, 3 px wide
    return lab


def _argmax(feats, text):
    return (feats @ text.T).argmax(-1)


def test_clean_v2_reproduces_the_labels_at_feature_resolution():
    text = _text(6)
    plan = ScenePlan(SimulatedVLMv2(**OFF), text, 6, 10)
    f = simulate_view_v2(_labels(), plan, 0)
    assert f.shape == (12, 16, 32)
    np.testing.assert_allclose(np.linalg.norm(f, axis=-1), 1.0, atol=1e-5)
    lab = _argmax(f, text)
    assert lab[5, 4] == 2 and lab[1, 1] == 0 and lab[6, 13] == 3


def test_consistent_confusion_is_the_same_wrong_class_in_most_views():
    text = _text(6)
    cfg = dataclasses.replace(SimulatedVLMv2(**OFF), consistent_confusion=True, consistent_confusion_classes=1.0,
                              consistent_confusion_views=0.8, consistent_confusion_strength=0.9)
    plan = ScenePlan(cfg, text, 6, 40)
    labels = np.zeros((48, 64), np.int64)
    assert plan.partner[0] == 1 and plan.confused[0]
    wrong = []
    for v in range(40):
        lab = _argmax(simulate_view_v2(labels, plan, v), text)
        wrong.append(float((lab == 1).mean()))
    wrong = np.array(wrong)
    # confused in most views (not outvotable), with an extent that varies from view to view
    assert (wrong > 0.3).mean() > 0.6 and wrong.std() > 0.05
    assert (wrong == 0).mean() < 0.4


def test_modality_gap_puts_cosines_in_clips_low_range_and_the_rule_sets_the_temperature():
    text = _text(6, d=64)
    cfg = dataclasses.replace(SimulatedVLMv2(**OFF), modality_gap=True)
    plan = ScenePlan(cfg, text, 6, 4)
    f = simulate_view_v2(_labels(), plan, 0)
    top = (f @ text.T).max(-1)
    assert 0.05 < np.median(top) < 0.45
    assert (_argmax(f, text)[5, 4]) == 2  # still the right class, just far from the text
    t = margin_temperature([f], text)
    assert 0.001 < t < 0.1
    lab, conf = classify(f, text, t)
    assert 0.2 < float(np.median(conf)) < 0.95  # the rule makes confidence mean something again
    _, conf_fixed = classify(f, text, 0.15)  # v1's temperature: a flat softmax, confidence near 1/K
    spread = lambda c: float(np.percentile(c, 90) - np.percentile(c, 10))  # noqa: E731
    assert float(np.median(conf_fixed)) < 0.5 and spread(conf) > 2 * spread(conf_fixed)


def test_patch_features_bleed_on_the_patch_grid():
    text = _text(6)
    fine = simulate_view_v2(_labels(), ScenePlan(SimulatedVLMv2(**OFF), text, 6, 4), 0)
    coarse = simulate_view_v2(_labels(), ScenePlan(dataclasses.replace(SimulatedVLMv2(**OFF), patch_stride=16), text, 6, 4), 0)
    assert (_argmax(fine, text) != _argmax(coarse, text)).mean() > 0.05
    assert _argmax(coarse, text)[5, 4] == 2  # the object's interior survives


def test_absorption_of_thin_objects_comes_in_runs_of_views():
    text = _text(6)
    cfg = dataclasses.replace(SimulatedVLMv2(**OFF), absorb_small=True, absorb_prob=0.5, absorb_corr_views=8,
                              absorb_thin_px=2.5, absorb_area=0.0)
    plan = ScenePlan(cfg, text, 6, 64)
    seen = np.array([(_argmax(simulate_view_v2(_labels(), plan, v), text)[8:11, 11] == 4).any() for v in range(64)])
    assert 0.15 < (~seen).mean() < 0.85
    flips = int((seen[1:] != seen[:-1]).sum())
    assert flips < 20  # runs, not a coin per view (independent draws would flip ~32 times)
    # the large objects are never absorbed
    assert all(_argmax(simulate_view_v2(_labels(), plan, v), text)[5, 4] == 2 for v in range(0, 64, 8))


def test_unlabelled_pixels_get_features_like_their_neighbours_not_a_marker():
    lab = _labels()
    lab[:, :6] = -1
    filled = fill_unlabelled(lab)
    assert (filled >= 0).all() and (filled[:, :6] == 0).all()
    text = _text(6)
    f = simulate_view_v2(lab, ScenePlan(SimulatedVLMv2(**OFF), text, 6, 4), 0)
    _, conf = classify(f, text, 0.1)
    assert _argmax(f, text)[5, 0] == 0 and conf[5, 0] > 0.5


def test_open_vocabulary_maps_scene_classes_by_name_and_adds_distractors():
    names, embed, k = vocabulary(["floor", "wall", "shelf", "lamp"], "scannet20")
    assert names[:4] == ["floor", "wall", "shelf", "lamp"] and embed[2] == "bookshelf" and k == 4
    assert set(names[4:]) == set(SCANNET20) - {"floor", "wall", "bookshelf"}
    assert vocabulary(["a", "b"], "none") == (["a", "b"], ["a", "b"], 2)
    with pytest.raises(ValueError, match="features.open_vocabulary"):
        vocabulary(["a"], "coco")

import dataclasses

import numpy as np

from backends.scoring import classify
from backends.vlm_simulated import SimulatedVLM, pooled_fractions, simulate_view

CLEAN = SimulatedVLM(boundary_blur=0, confusion_prob=0, missed_per_view=0, lowconf_fraction=0, lowconf_strength=0,
                     noise_std=0)


def _labels():
    lab = np.zeros((48, 64), np.int64)
    lab[:, 32:] = 1
    lab[10:30, 8:24] = 2  # an object of 320 px
    lab[36:44, 40:56] = 3
    return lab


def _text(K=4, D=64, seed=0):
    """Class embeddings with inter-class cosine ~0.4, like MiniLM's embeddings of class names."""
    rng = np.random.default_rng(seed)
    r = rng.standard_normal((K + 1, D))
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    t = (np.sqrt(0.4) * r[:1] + np.sqrt(0.6) * r[1:]).astype(np.float32)
    return t / np.linalg.norm(t, axis=1, keepdims=True)


def test_pooled_fractions_and_clean_features():
    lab = _labels()
    frac = pooled_fractions(lab, 4, 4)
    assert frac.shape == (12, 16, 4)
    np.testing.assert_allclose(frac.sum(-1), 1.0)
    text = _text()
    f = simulate_view(lab, text, 0, CLEAN)
    pred, conf = classify(f, text, 0.1)
    major = frac.max(-1) > 0.5
    np.testing.assert_array_equal(pred[major], frac.argmax(-1)[major])  # uncorrupted: argmax = block majority
    pure = frac.max(-1) == 1
    np.testing.assert_allclose(f[pure], text[frac[pure].argmax(-1)], atol=1e-5)


def test_confusions_flip_whole_objects_and_differ_per_view():
    lab = _labels()
    text = _text()
    cfg = dataclasses.replace(CLEAN, confusion_prob=1.0, confusion_strength=0.9, confusion_max_area=0.2)
    frac = pooled_fractions(lab, 4, 4)
    inside2 = frac[..., 2] == 1
    flipped = []
    for v in range(6):
        pred, _ = classify(simulate_view(lab, text, v, cfg), text, 0.1)
        assert len(np.unique(pred[inside2])) == 1 and pred[inside2][0] != 2  # one wrong class, whole object
        # The two big halves (> 20 % of the image) are never confused.
        assert (pred[frac[..., 0] == 1] == 0).all()
        flipped.append(int(pred[inside2][0]))
    assert len(set(flipped)) > 1  # the confusable partner differs from view to view


def test_seeded_corruptions_lower_accuracy_and_confidence():
    lab = _labels()
    text = _text(K=12)  # a vocabulary the size of the demo's
    cfg = SimulatedVLM(min_object_px=16)
    a = simulate_view(lab, text, 3, cfg)
    np.testing.assert_array_equal(a, simulate_view(lab, text, 3, cfg))
    assert np.abs(a - simulate_view(lab, text, 4, cfg)).max() > 0.1
    frac = pooled_fractions(lab, 12, 4)
    accs, confs = [], []
    for v in range(8):
        pred, conf = classify(simulate_view(lab, text, v, cfg), text, 0.1)
        accs.append((pred == frac.argmax(-1)).mean())
        confs.append((conf > 0.45).mean())
    clean_pred, clean_conf = classify(simulate_view(lab, text, 0, CLEAN), text, 0.1)
    assert np.mean(accs) < 0.9 and np.mean(confs) < (clean_conf > 0.45).mean() - 0.05
    np.testing.assert_allclose(np.linalg.norm(a, axis=-1), 1.0, atol=1e-5)


def test_unlabelled_pixels_look_like_their_surroundings_not_like_a_void_marker():
    """The ground truth's unlabelled mask must not show in the features (it would leak into step a):
    a void band reads as the class around it, exactly as confidently."""
    lab = _labels()
    void = lab.copy()
    void[:, 12:20] = -1  # inside class 0's area, columns 12..19 -> feature columns 3, 4
    text = _text()
    f_full, f_void = simulate_view(lab, text, 0, CLEAN), simulate_view(void, text, 0, CLEAN)
    pred, conf = classify(f_void, text, 0.1)
    ref_pred, ref_conf = classify(f_full, text, 0.1)
    np.testing.assert_array_equal(pred[:, 3:5], ref_pred[:, 3:5])
    np.testing.assert_allclose(conf[:, 3:5], ref_conf[:, 3:5], atol=1e-5)

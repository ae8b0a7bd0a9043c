import dataclasses

import numpy as np
import pytest

from pipeline.stage import Context, Inputs, Outputs, StageError, memory_artifact
from stages import backproject
from tests.stages._crr_scene import features_artifact, make_scene, onehot_text


def _confident(mask: np.ndarray):
    out = Outputs()
    out.add("confident", mask, ("view", "fy", "fx"))
    return memory_artifact("confidence", out)


def _run(ingest, depth, feats, confident, voxel_size=0.25):
    p = dataclasses.replace(backproject.Params(), voxel_size=voxel_size)
    return backproject.run(p, Inputs({"ingest": ingest, "depth": depth, "features": feats,
                                      "confidence": confident}), Context())


def test_average_pool_per_voxel_and_train_views_only():
    ingest, depth = make_scene(num_views=3, test_every=3)  # view 0 is a test view
    text = onehot_text()
    N, fh, fw = 3, 12, 16
    feats = np.zeros((N, fh, fw, 8), np.float32)
    feats[0, ..., 2] = 1.0  # the test view says 'painting' everywhere: it must not reach 3D
    feats[1, ..., 0] = 1.0
    feats[2, ..., 1] = 1.0
    confident = np.ones((N, fh, fw), bool)
    confident[1, :, 0] = False  # one unconfident column of view 1
    out = _run(ingest, depth, features_artifact(feats, text, 4), _confident(confident))
    F = out.arrays["voxel_features"].data.astype(np.float32)
    counts = out.arrays["voxel_counts"].data
    assert counts.sum() == 2 * fh * fw - fh  # every confident pixel of the two train views, once
    assert np.abs(F[:, 2]).max() == 0.0
    # Each voxel is e0, e1 or their normalised mean, by which views reached it.
    both = (F[:, 0] > 0) & (F[:, 1] > 0)
    np.testing.assert_allclose(F[both, :2], 1 / np.sqrt(2), atol=1e-3)
    assert both.any() and (~both).any()
    np.testing.assert_allclose(np.linalg.norm(F, axis=1), 1.0, atol=1e-3)
    # Surfaces at z = 2 m and 3 m with 0.25 m voxels: k = 8 and 12 exactly.
    assert set(out.arrays["voxel_coords"].data[:, 2].tolist()) == {8, 12}


def test_lifted_voxels_match_the_pinhole_formula():
    ingest, depth = make_scene(num_views=1)
    feats = np.zeros((1, 12, 16, 8), np.float32)
    feats[..., 0] = 1
    out = _run(ingest, depth, features_artifact(feats, onehot_text(), 4), _confident(np.ones((1, 12, 16), bool)),
               voxel_size=0.1)
    K = ingest.np("K")[0]
    d = depth.np("depth")[0]
    rows, cols = np.arange(12) * 4 + 2, np.arange(16) * 4 + 2
    vv, uu = np.meshgrid(rows, cols, indexing="ij")
    z = d[vv, uu]
    pts = np.stack([(uu - K[0, 2]) / K[0, 0] * z, (vv - K[1, 2]) / K[1, 1] * z, z], -1).reshape(-1, 3)
    expected = {tuple(c) for c in np.floor(pts / 0.1).astype(int).tolist()}
    assert {tuple(c) for c in out.arrays["voxel_coords"].data.tolist()} == expected


def test_invalid_depth_is_skipped():
    ingest, depth = make_scene(num_views=1)
    d = depth.np("depth").copy()
    d[0, :24] = np.nan  # the top half has no depth
    dep = Outputs()
    dep.add("depth", d, ("view", "y", "x"))
    dep.add("valid", np.isfinite(d), ("view", "y", "x"))
    feats = np.zeros((1, 12, 16, 8), np.float32)
    feats[..., 0] = 1
    out = _run(ingest, memory_artifact("depth", dep), features_artifact(feats, onehot_text(), 4),
               _confident(np.ones((1, 12, 16), bool)))
    assert out.arrays["voxel_counts"].data.sum() == 6 * 16  # feature rows 6..11 only


def test_mismatched_feature_size_is_an_error():
    ingest, depth = make_scene(num_views=1)
    feats = np.zeros((1, 10, 16, 8), np.float32)
    feats[..., 0] = 1
    with pytest.raises(StageError, match="features"):
        _run(ingest, depth, features_artifact(feats, onehot_text(), 4), _confident(np.ones((1, 10, 16), bool)))


def test_no_confident_pixel_is_a_stage_error():
    ingest, depth = make_scene(num_views=1)
    feats = np.zeros((1, 12, 16, 8), np.float32)
    feats[..., 0] = 1
    with pytest.raises(StageError, match="no confident, depth-valid feature pixel"):
        _run(ingest, depth, features_artifact(feats, onehot_text(), 4), _confident(np.zeros((1, 12, 16), bool)))

import dataclasses

import numpy as np
import pytest

from backends.scoring import classify
from pipeline.stage import ArtifactView, Context, Inputs, StageError, memory_artifact
from stages import features
from tests.backends._tiny_models import tiny_clip
from tests.stages._crr_scene import make_scene


def _run(ingest, **kw):
    return features.run(dataclasses.replace(features.Params(), **kw), Inputs({"ingest": ingest}), Context())


def _with(ingest: ArtifactView, attrs=None, **arrays) -> ArtifactView:
    data = {n: ingest[n] for n in ingest.names()}
    data.update(arrays)
    return ArtifactView("ingest", "test", data, {**ingest.attrs, **(attrs or {})})


def test_simulated_streams_float16_features_with_consistent_labels():
    ingest, _ = make_scene(num_views=3, height=48, width=64)
    out = _run(ingest)
    assert out.arrays["features"].shape == (3, 12, 16, 384) and out.arrays["features"].dtype == np.float16
    # Labels first: the frames must still be right (computed on demand).
    labels = np.stack(list(out.arrays["labels"].frames))
    art = memory_artifact("features", _run(ingest))
    F = art.np("features")
    lab, conf = classify(F, art.np("text_embeddings"), art.attrs["temperature"])
    np.testing.assert_array_equal(labels, lab)
    np.testing.assert_allclose(art.np("confidence"), conf, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(F.astype(np.float32), axis=-1), 1.0, atol=3e-3)
    assert art.attrs["feature_scale"] == 4 and art.attrs["feature_dim"] == 384 and art.attrs["simulated"]
    assert art.strings("class_names") == ["wall", "door", "painting"]
    gt = ingest.np("labels")[:, 2::4, 2::4]
    acc = (lab == gt).mean()
    assert 0.4 < acc < 0.97  # corrupted, yet mostly right
    # Seeded: the same params give the same features; another seed does not.
    np.testing.assert_array_equal(memory_artifact("features", _run(ingest)).np("features"), F)
    from backends.vlm_simulated import SimulatedVLM

    reseeded = _run(ingest, simulated=SimulatedVLM(seed=1))  # the simulator's own (nested) seed
    assert np.abs(memory_artifact("features", reseeded).np("features") - F).max() > 0.1


def test_simulated_needs_labels():
    ingest, _ = make_scene(num_views=1)
    with pytest.raises(StageError, match="features.backend"):
        _run(_with(ingest, {"has_labels": False}))


def test_duplicate_or_empty_class_names():
    ingest, _ = make_scene(num_views=1)
    with pytest.raises(StageError, match="duplicate class name 'wall'"):
        _run(_with(ingest, class_names=np.asarray(["wall", "door", "wall"], dtype=object)))
    with pytest.raises(StageError, match="empty name"):
        _run(_with(ingest, class_names=np.asarray(["wall", "", "door"], dtype=object)))


def test_precomputed_files_and_size_checks(tmp_path):
    ingest, _ = make_scene(num_views=2, height=48, width=64)
    rng = np.random.default_rng(0)
    text = rng.standard_normal((3, 8)).astype(np.float32)
    np.save(tmp_path / "text_embeddings.npy", text)
    for v in range(2):
        np.save(tmp_path / f"{v:04d}.npy", rng.standard_normal((24, 32, 8)).astype(np.float32))
    out = memory_artifact("features", _run(ingest, backend="precomputed", features_dir=str(tmp_path)))
    assert out.np("features").shape == (2, 24, 32, 8) and out.attrs["feature_scale"] == 2
    assert len(features.raw_inputs(features.Params(backend="precomputed", features_dir=str(tmp_path)))) == 3
    np.save(tmp_path / "0001.npy", rng.standard_normal((24, 30, 8)).astype(np.float32))
    with pytest.raises(StageError, match="0001.npy has shape"):
        memory_artifact("features", _run(ingest, backend="precomputed", features_dir=str(tmp_path)))
    np.save(tmp_path / "0000.npy", rng.standard_normal((20, 32, 8)).astype(np.float32))
    with pytest.raises(StageError, match="features for 48x64 images"):
        _run(ingest, backend="precomputed", features_dir=str(tmp_path))
    with pytest.raises(StageError, match="features.features_dir"):
        _run(ingest, backend="precomputed")


def test_clip_backend_on_a_tiny_checkpoint(tmp_path):
    ingest, _ = make_scene(num_views=2, height=48, width=64)
    ckpt = tiny_clip(tmp_path / "clip")
    out = memory_artifact("features", _run(ingest, backend="clip", checkpoint=str(ckpt), clip_short_side=32,
                                           temperature=0.01))
    assert out.np("features").shape == (2, 12, 16, 16)
    assert out.np("text_embeddings").shape == (3, 16) and out.attrs["text_encoder"] == "clip"
    files = features.raw_inputs(features.Params(backend="clip", checkpoint=str(ckpt)))
    assert any(f.name == "model.safetensors" for f in files)
    with pytest.raises(StageError, match="features.checkpoint"):
        _run(ingest, backend="clip")

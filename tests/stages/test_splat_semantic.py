import numpy as np
import pytest
import torch

import semantic.rendering as rendering
from pipeline.stage import Context, Inputs, Outputs, StageError, memory_artifact
from semantic.rendering import Camera, Geometry, render_channels
from semantic.toy import two_class_scene
from stages import autoencoder, fuse, splat_semantic


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(autouse=True)
def dense_reference_renderer(monkeypatch):
    monkeypatch.setattr(rendering, "RENDER_BACKEND", "reference")


@pytest.fixture(scope="module")
def scene():
    s = two_class_scene(feature_dim=16)
    s["fuse"] = memory_artifact("fuse", fuse.run(fuse.Params(), Inputs(s), Context()))
    s["autoencoder"] = memory_artifact("autoencoder", autoencoder.run(autoencoder.Params(epochs=25, min_steps=0), Inputs(s), Context()))
    return s


def test_latents_start_at_the_nearest_point(scene):
    out = splat_semantic.run(splat_semantic.Params(iterations=0), Inputs(scene), Context())
    init = out.arrays["init_latents"].data
    # toy SfM points are the Gaussian centres (jittered by 1 cm): point i is Gaussian i's nearest
    assert np.allclose(init, scene["autoencoder"].np("point_latents"))


def test_field_fitted_from_swapped_init_renders_the_right_labels(scene):
    """Start every Gaussian at the other class's latent; the fit must undo that on unseen views."""
    ae = scene["autoencoder"]
    tz = ae.np("text_latents")
    wrong = tz[1 - scene["fuse"].np("labels").clip(0, 1)]
    o = Outputs()
    for n in ae.names():
        a = np.asarray(ae[n])
        o.add(n, wrong if n == "point_latents" else a, tuple(f"d{i}" for i in range(a.ndim)))
    o.attrs.update(ae.attrs)
    s = {**scene, "autoencoder": memory_artifact("autoencoder", o)}
    out = splat_semantic.run(splat_semantic.Params(iterations=80, lr=0.02), Inputs(s), Context())
    latents = torch.as_tensor(out.arrays["latents"].data)
    loss = out.arrays["loss"].data
    assert loss[-5:].mean() < 0.5 * loss[:5].mean()
    assert out.attrs["latent_dim"] == 6 and out.attrs["step_ms"] > 0
    ingest, rgb = s["ingest"], s["splat_rgb"]
    geom = Geometry.from_raw(*(torch.as_tensor(rgb.np(n)) for n in ("means", "log_scales", "quats", "opacity_logits")))
    for v in ingest.np("test"):
        with torch.no_grad():
            F = render_channels(geom, latents, Camera.from_ingest(ingest, int(v)))
        pred = (torch.nn.functional.normalize(F, dim=-1) @ torch.nn.functional.normalize(torch.as_tensor(tz), dim=-1).T).argmax(-1).numpy()
        gt = ingest.np("labels")[v]
        assert (pred[gt >= 0] == gt[gt >= 0]).mean() > 0.95


def test_view_accuracy(s, latents: np.ndarray, text: np.ndarray) -> float:
    """Share of labelled test-view pixels whose rendered field's nearest text is the true class."""
    ingest, rgb = s["ingest"], s["splat_rgb"]
    geom = Geometry.from_raw(*(torch.as_tensor(rgb.np(n)) for n in ("means", "log_scales", "quats", "opacity_logits")))
    hits, total = 0, 0
    for v in ingest.np("test"):
        with torch.no_grad():
            F = render_channels(geom, torch.as_tensor(latents), Camera.from_ingest(ingest, int(v)))
        pred = (torch.nn.functional.normalize(F, dim=-1) @ torch.nn.functional.normalize(torch.as_tensor(text), dim=-1).T).argmax(-1).numpy()
        gt = ingest.np("labels")[v]
        hits += int((pred[gt >= 0] == gt[gt >= 0]).sum())
        total += int((gt >= 0).sum())
    return hits / max(total, 1)


test_view_accuracy.__test__ = False  # a helper, not a test


def test_full_dimension_baseline_runs_at_D(scene):
    out = splat_semantic.run(splat_semantic.Params(iterations=30, latent_mode="full"), Inputs(scene), Context())
    assert out.arrays["latents"].data.shape == (221, 16)
    assert out.attrs["latent_dim"] == 16 and out.attrs["latent_mode"] == "full"
    assert out.attrs["estimated_step_memory_gb"] > 0
    loss = out.arrays["loss"].data
    assert np.isfinite(loss).all() and loss[-5:].mean() < loss[:5].mean()
    assert test_view_accuracy(scene, out.arrays["latents"].data, scene["features"].np("text_embeddings")) > 0.95


def test_training_free_lift_is_the_weighted_mean_of_pixel_features(scene):
    out = splat_semantic.run(splat_semantic.Params(latent_mode="lift"), Inputs(scene), Context())
    lifted = out.arrays["latents"].data
    assert lifted.shape == (221, 16) and out.attrs["latent_mode"] == "lift" and out.attrs["iterations"] == 0
    np.testing.assert_allclose(np.linalg.norm(lifted, axis=1), 1.0, atol=1e-5)
    # the toy's table has one row per class: a Gaussian seen only by one class's pixels gets that row
    table = scene["assign"].np("features").astype(np.float32)
    table /= np.linalg.norm(table, axis=1, keepdims=True)
    best = (lifted @ table.T).max(axis=1)
    assert np.median(best) > 0.99
    assert test_view_accuracy(scene, lifted, scene["features"].np("text_embeddings")) > 0.95


def test_full_dimension_over_the_memory_limit_is_a_stage_error(scene):
    with pytest.raises(StageError, match="splat_semantic.max_memory_gb"):
        splat_semantic.run(splat_semantic.Params(iterations=5, latent_mode="full", max_memory_gb=1e-6), Inputs(scene), Context())


def test_joint_refinement_outputs_geometry(scene):
    out = splat_semantic.run(splat_semantic.Params(iterations=3, refine_geometry=True, downsample=2), Inputs(scene), Context())
    assert out.arrays["means"].data.shape == (221, 3) and out.arrays["sh"].data.shape == (221, 1, 3)
    assert out.attrs["fit_width"] == 16 and out.attrs["fit_height"] == 12
    # L_color moved the geometry, a little: three Adam steps from splat_rgb's
    before = scene["splat_rgb"].np("means")
    moved = np.abs(out.arrays["means"].data - before).max()
    assert 0 < moved < 0.05 and np.isfinite(out.arrays["sh"].data).all()


def test_consensus_labels_switch(scene):
    on = splat_semantic.run(splat_semantic.Params(iterations=2, consensus_labels=True), Inputs(scene), Context())
    off = splat_semantic.run(splat_semantic.Params(iterations=2, consensus_labels=False), Inputs(scene), Context())
    assert on.arrays["consensus_class"].data.shape == (221,)
    assert 0.9 < on.attrs["consensus_agreement"] <= 1.0  # the toy's CRR labels are the truth
    assert "consensus_class" not in off.arrays and off.attrs["consensus_agreement"] is None

import numpy as np
import pytest
import torch

import semantic.query as query
import semantic.rendering as rendering
from pipeline.stage import Context, Inputs, StageError, memory_artifact
from semantic.toy import two_class_scene
from stages import autoencoder, fuse, render, splat_semantic


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(autouse=True)
def offline_toy_backends(monkeypatch):
    """Dense renderer; 'text encoder' mapping the canonical negatives to fixed random 16-D vectors."""
    monkeypatch.setattr(rendering, "RENDER_BACKEND", "reference")
    rng = np.random.default_rng(7)
    table = {t: v for t, v in zip(("object", "things", "stuff", "texture"), rng.normal(size=(4, 16)).astype(np.float32))}
    monkeypatch.setattr(query, "encode_texts", lambda texts, name="minilm", checkpoint="": np.stack([table[t] for t in texts]))


@pytest.fixture(scope="module")
def scene():
    import semantic.rendering as r
    saved, r.RENDER_BACKEND = r.RENDER_BACKEND, "reference"
    try:
        s = two_class_scene(feature_dim=16)
        s["fuse"] = memory_artifact("fuse", fuse.run(fuse.Params(), Inputs(s), Context()))
        s["autoencoder"] = memory_artifact("autoencoder", autoencoder.run(autoencoder.Params(epochs=25, min_steps=0), Inputs(s), Context()))
        s["splat_semantic"] = memory_artifact("splat_semantic", splat_semantic.run(splat_semantic.Params(iterations=40), Inputs(s), Context()))
    finally:
        r.RENDER_BACKEND = saved
    return s


def test_test_views_get_labels_relevancy_and_rgb(scene):
    out = render.run(render.Params(), Inputs(scene), Context())
    ingest = scene["ingest"]
    test = ingest.np("test")
    maps, labels, rel, rgb = (out.arrays[n].data for n in ("latent_maps", "labels", "relevancy", "rgb"))
    assert maps.shape == (2, 24, 32, 6) and maps.dtype == np.float16
    assert rel.shape == (2, 2, 24, 32) and rgb.shape == (2, 24, 32, 3) and rgb.dtype == np.uint8
    gt = ingest.np("labels")[test]
    seen = gt >= 0
    assert (labels[seen] == gt[seen]).mean() > 0.95
    # the relevancy of "sofa" (class 0) is higher on sofa pixels than on lamp pixels, and vice versa
    for c in (0, 1):
        assert rel[:, c][gt == c].astype(np.float32).mean() > rel[:, c][gt == 1 - c].astype(np.float32).mean() + 0.2
    # RGB: the sofa is red, the lamp blue
    red = rgb[gt == 0].mean(0)
    blue = rgb[gt == 1].mean(0)
    assert red[0] > 150 > red[2] and blue[2] > 150 > blue[0]
    assert out.attrs["render_ms"] > 0


def test_relevancy_uses_lerf_formula_with_encoded_negatives(scene):
    out = render.run(render.Params(), Inputs(scene), Context())
    F = torch.as_tensor(out.arrays["latent_maps"].data[0, 12, 5].astype(np.float32))
    space = query.FieldSpace.from_artifacts(scene["splat_semantic"], scene["autoencoder"])
    neg = torch.nn.functional.normalize(space.negatives(), dim=-1)
    tz = torch.nn.functional.normalize(torch.as_tensor(scene["autoencoder"].np("text_latents")), dim=-1)
    f = torch.nn.functional.normalize(F, dim=0)
    expected = min(torch.softmax(10 * torch.stack([f @ tz[0], f @ n]), 0)[0].item() for n in neg)
    assert float(out.arrays["relevancy"].data[0, 0, 12, 5]) == pytest.approx(expected, abs=5e-3)


def test_mismatched_field_is_a_clear_error(scene):
    from pipeline.stage import Outputs
    o = Outputs()
    o.add("latents", np.zeros((3, 6), np.float32), ("gaussian", "latent"))
    o.attrs.update(latent_mode="autoencoder")
    with pytest.raises(StageError, match="splat_semantic.latents"):
        render.run(render.Params(), Inputs({**scene, "splat_semantic": memory_artifact("splat_semantic", o)}), Context())

"""The torch-free query steps (`semantic.light`) against their torch twins, and the one-shot
`LightQuerier` against `Querier` on the toy scene: the same selection, box and masks."""

from pathlib import Path

import numpy as np
import pytest
import torch

import semantic.query as query
import semantic.rendering as rendering
from apps import query as query_app
from semantic import light
from semantic.autoencoder import LatentAutoencoder
from semantic.relevancy import lerf_relevancy
from tests.apps.test_query_edit import scene  # noqa: F401 - the toy scene, module fixture


def test_relevancy_g_and_contrast_set_match_torch():
    rng = np.random.default_rng(0)
    field, pos, neg = (rng.normal(size=s).astype(np.float32) for s in ((7, 5, 6), (3, 6), (9, 6)))
    ref = lerf_relevancy(torch.as_tensor(field), torch.as_tensor(pos), torch.as_tensor(neg)).numpy()
    assert np.allclose(light.lerf_relevancy(field, pos, neg), ref, atol=1e-6)
    ae = LatentAutoencoder(feature_dim=32, latent_dim=6)
    f = rng.normal(size=(4, 32)).astype(np.float32)
    with torch.no_grad():
        assert np.allclose(light.encode_g(ae.to_arrays(), f), ae.encode(torch.as_tensor(f)).numpy(), atol=1e-5)
    T = rng.normal(size=(5, 32)).astype(np.float32)
    Tf = rng.normal(size=(5, 6)).astype(np.float32)
    canon = rng.normal(size=(4, 6)).astype(np.float32)
    got = light.contrast_set(T[2] + 0.01, T, Tf, canon)
    ref = query.contrast_set(T[2] + 0.01, T, torch.as_tensor(Tf), torch.as_tensor(canon)).numpy()
    assert np.array_equal(got, ref) and len(got) == 4 + 4


def test_largest_cluster_keeps_the_biggest_blob_and_drops_strays():
    rng = np.random.default_rng(1)
    big = rng.normal(scale=0.05, size=(300, 3))
    small = rng.normal(scale=0.05, size=(100, 3)) + [3.0, 0, 0]
    stray = rng.uniform(-5, 5, size=(20, 3))
    pts = np.concatenate([big, small, stray, rng.uniform(-5, 5, size=(500, 3))])
    sel = np.zeros(len(pts), bool)
    sel[:420] = True
    got = light.largest_cluster(pts, sel)
    assert got[:300].all() and not got[300:].any()
    torch_side = query.largest_cluster(torch.as_tensor(pts), torch.as_tensor(sel)).numpy()
    assert np.array_equal(got, torch_side)
    assert not light.largest_cluster(pts, np.zeros(len(pts), bool)).any()


class TableEncoder:
    def __init__(self, table):
        self.table = table

    def encode(self, texts):
        return np.stack([self.table[t] for t in texts])



def toy_session(scene, monkeypatch, tmp_path):
    """The toy scene behind a session-like class (reference renderer, the table text encoder)."""
    s, table = scene
    monkeypatch.setattr(rendering, "RENDER_BACKEND", "reference")
    import backends.minilm_numpy as mn
    monkeypatch.setattr(mn, "load_numpy_minilm", lambda: TableEncoder(table))

    class Session:
        outputs_dir = tmp_path
        params = {}

        def open_latest(self, stage):
            return s[stage]
    return Session


@pytest.mark.usefixtures("one_thread")
@pytest.mark.parametrize("text", ["couch", "lamp"])
def test_light_querier_answers_as_the_torch_querier(scene, monkeypatch, tmp_path, text):  # noqa: F811
    s, table = scene
    monkeypatch.setattr(query, "encode_texts", lambda texts, name="minilm", checkpoint="": np.stack([table[t] for t in texts]))
    Session = toy_session(scene, monkeypatch, tmp_path)
    monkeypatch.setattr("pipeline.api.session", lambda config, overrides=(): Session())
    loaded = query_app.load_scene("demo.yaml", [])
    views = s["ingest"].np("test").tolist()
    heavy = query_app.Querier(loaded, views)
    from stages.render import scene_arrays
    lightq = query_app.LightQuerier(Session(), s["ingest"], s["render"], s["features"], s["autoencoder"],
                                    s["splat_semantic"].np("latents").astype(np.float32),
                                    scene_arrays(s["splat_rgb"], s["splat_semantic"]), views, "vocabulary", query_app.RELEVANCY_THRESHOLD, 0.1)
    a, _ = heavy.answer(text, tmp_path / "torch", tmp_path / "torch.ply")
    b, _ = lightq.answer(text, tmp_path / "light", tmp_path / "light.ply")
    assert a[0] == b[0] and int(a[0].split(":")[1].split()[0]) > 0
    import cv2
    for v in views:
        m1 = cv2.imread(str(tmp_path / "torch" / f"view{v:03d}_mask.png"), cv2.IMREAD_GRAYSCALE)
        m2 = cv2.imread(str(tmp_path / "light" / f"view{v:03d}_mask.png"), cv2.IMREAD_GRAYSCALE)
        assert (m1 != m2).mean() < 0.001  # float16 maps: a pixel at the threshold may flip


@pytest.mark.usefixtures("one_thread")
def test_one_shot_cli_query_takes_the_light_path_and_writes_its_pngs(scene, monkeypatch, tmp_path):  # noqa: F811
    """`econsg query CONFIG TEXT` (one text, the test views) answers through LightQuerier end to end."""
    import typer
    from typer.testing import CliRunner

    s, table = scene
    monkeypatch.delenv("ECONSG_QUERY_TORCH", raising=False)
    Session = toy_session(scene, monkeypatch, tmp_path)
    from stages.render import scene_arrays
    views = s["ingest"].np("test").tolist()
    opened = []

    def light_open(config, overrides, view, negatives, threshold, min_opacity):
        opened.append(config)
        return query_app.LightQuerier(Session(), s["ingest"], s["render"], s["features"], s["autoencoder"],
                                      s["splat_semantic"].np("latents").astype(np.float32),
                                      scene_arrays(s["splat_rgb"], s["splat_semantic"]), views, negatives,
                                      threshold, min_opacity)
    monkeypatch.setattr(query_app.LightQuerier, "open", staticmethod(light_open))
    monkeypatch.setattr(query_app, "load_scene", lambda *a, **k: pytest.fail("the one-shot query loaded the torch path"))
    app = typer.Typer()
    app.callback()(lambda: None)
    query_app.register(app)
    res = CliRunner().invoke(app, ["query", "demo.yaml", "couch"])
    assert res.exit_code == 0, res.output
    assert opened and "PNGs in" in res.output and "Gaussians" in res.output
    folder = res.output.split("PNGs in ")[1].split(";")[0].strip()
    assert all((Path(folder) / f"view{v:03d}_mask.png").is_file() for v in views)

"""The whole graph on a small synthetic room, through the runner, as a user runs it.

A tiny CPU path of every stage (STYLE.md): few views, low resolution, few iterations. It checks
the artifacts chain, the published files exist, and the method's claims hold in direction.
"""

import json

import pytest

from pipeline.runner import Session

TINY = """
name: tiny
scene: {format: synthetic, synthetic: {width: 128, height: 96, num_views: 24}, test_every: 6}
splat_rgb: {train: {iterations: 500, max_gaussians: 20000}}
splat_semantic: {iterations: 300}
"""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    cfg = root / "tiny.yaml"
    cfg.write_text(TINY)
    import os

    old = {k: os.environ.get(k) for k in ("ECONSG_CACHE", "ECONSG_OUTPUTS")}
    os.environ["ECONSG_CACHE"] = str(root / "cache")
    os.environ["ECONSG_OUTPUTS"] = str(root / "outputs")
    first = Session(cfg).run()
    yield dict(cfg=cfg, root=root, first=first)
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def test_every_stage_ran_then_nothing_reruns(tiny):
    names = Session(tiny["cfg"]).graph.names
    assert tiny["first"].ran == names
    assert names[-1] == "report" and len(names) == 16
    assert Session(tiny["cfg"]).run().ran == []


def test_metrics_json_has_the_design_keys_and_crr_helps(tiny):
    m = json.loads((tiny["root"] / "outputs" / "tiny" / "metrics.json").read_text())
    for k in ("miou", "macc", "psnr", "miou_2d_raw", "miou_2d_crr", "timings_s", "num_gaussians", "latent_dim"):
        assert k in m, k
    assert 0 <= m["miou"] <= 1 and 0 <= m["macc"] <= 1
    assert m["latent_dim"] == 6
    assert m["miou_2d_crr"] > m["miou_2d_raw"] + 0.1
    assert m["miou"] > m["miou_2d_raw"]
    assert m["psnr"] > 15
    assert set(m["timings_s"]) >= {"ingest", "splat_rgb", "assign", "splat_semantic"}


def test_report_is_written_and_says_features_are_simulated(tiny):
    html = (tiny["root"] / "outputs" / "tiny" / "report.html").read_text()
    assert "SIMULATED" in html and "<img" in html


def test_a_threshold_change_reruns_only_crr_onwards(tiny):
    s = Session(tiny["cfg"], ["confidence.tau1=0.5"])
    stale = [st.name for st in s.status() if st.state != "fresh"]
    assert stale[0] == "confidence"
    assert "splat_rgb" not in stale and "sfm" not in stale and "features" not in stale
    reasons = {st.name: st.reasons for st in s.status()}
    assert reasons["confidence"] == ["params changed: confidence.tau1 0.45 -> 0.5"] or \
        reasons["confidence"] == ["never run"]


def _copy_scene(src_root, dst_root, scene="tiny"):
    import shutil

    shutil.copytree(src_root / scene, dst_root / scene, ignore=shutil.ignore_patterns(".lock", ".tmp-*"))


def _scramble_ground_truth(cache_root, cfg):
    """Rewrite ingest's artifact in `cache_root`, under its own key, with the labels permuted and
    shifted: what every stage but features (whose artifact was made from the true labels) now sees."""
    import numpy as np

    from pipeline.stage import Outputs

    s = Session(cfg, cache=cache_root)
    key = s.plan["ingest"].key
    art = s.store.open("ingest", key)
    out = Outputs()
    for name in art.names():
        a = art[name]
        data = np.asarray(a[...])
        if name == "labels":
            rng = np.random.default_rng(7)
            perm = rng.permutation(int(data.max()) + 1)
            data = np.where(data >= 0, perm[np.maximum(data, 0)], -1)
            data = np.roll(data, 5, axis=2).astype(np.int16)
        out.add(name, data, tuple(a.metadata.dimension_names), ground_truth=name in art.ground_truth)
    s.store.write("ingest", key, out, attrs=dict(art.attrs), replace=True)


def test_no_stage_but_features_evaluate_and_report_sees_ground_truth(tiny, tmp_path):
    """Scramble the labels every stage but `features` sees: each artifact from confidence to render
    is bit-identical, while evaluate's scores (which read the labels) change."""
    import numpy as np
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)  # bit-identical reruns on one thread (the kernels' own partition)
    try:
        plain, scrambled = tmp_path / "plain", tmp_path / "scrambled"
        for root in (plain, scrambled):
            _copy_scene(tiny["root"] / "cache", root)
        _scramble_ground_truth(scrambled, tiny["cfg"])
        for root in (plain, scrambled):
            res = Session(tiny["cfg"], cache=root, outputs=root / "out").run(force=["confidence"])
            assert "confidence" in res.ran and "render" in res.ran
    finally:
        torch.set_num_threads(n)
    a, b = Session(tiny["cfg"], cache=plain), Session(tiny["cfg"], cache=scrambled)
    for stage in ("confidence", "backproject", "vote", "prompt", "assign", "fuse", "autoencoder",
                  "splat_semantic", "render"):
        x, y = a.open_latest(stage), b.open_latest(stage)
        assert x.names() == y.names(), stage
        for name in x.names():
            u, v = np.asarray(x[name][...]), np.asarray(y[name][...])
            assert u.dtype == v.dtype and u.shape == v.shape and u.tobytes() == v.tobytes(), f"{stage}/{name}"
    ev_a, ev_b = a.open_latest("evaluate").attrs, b.open_latest("evaluate").attrs
    assert ev_a["miou"] != ev_b["miou"]  # the scrambled labels did reach the stages that may read them


def test_a_stage_reading_ground_truth_it_did_not_declare_fails_naming_it(tiny):
    from pipeline.stage import InputError

    s = Session(tiny["cfg"])
    inputs = s._open_inputs("assign")
    with pytest.raises(InputError, match="assign read the ground-truth array ingest/labels"):
        inputs["ingest"]["labels"]
    assert "labels" not in inputs["ingest"] and "images" in inputs["ingest"]
    with pytest.raises(InputError, match="stage assign read stage 'splat_rgb', which is not in its INPUTS"):
        inputs["splat_rgb"]
    ev = s._open_inputs("evaluate")
    assert ev["ingest"]["labels"].shape[0] > 0


def test_damage_to_every_stage_is_seen_and_the_next_run_heals_it(tiny):
    """Every stage's real artifact damaged (a deleted or truncated chunk, corrupt array or root
    metadata, in turn): status names each; the expensive ones are put back from a copy, and one
    run recomputes exactly the damaged cheap ones, after which everything verifies."""
    import shutil

    from pipeline import integrity

    s = Session(tiny["cfg"])
    backup = tiny["root"] / "backup"
    kinds = ["delete", "truncate", "array metadata", "root metadata"]
    damaged_arrays = {}
    for i, name in enumerate(s.graph.names):
        art = s.store.artifact_path(name, s.plan[name].key)
        shutil.copytree(art, backup / name)
        files = integrity.read_manifest(integrity.LocalFiles(art))[0]["files"]
        chunk = sorted(k for k in files if "/c/" in k)[0]
        array = chunk.split("/c/")[0]
        kind = kinds[i % len(kinds)]
        if kind == "delete":
            (art / chunk).unlink()
        elif kind == "truncate":
            (art / chunk).write_bytes((art / chunk).read_bytes()[:-1])
        elif kind == "array metadata":
            (art / array / "zarr.json").write_text("{")
        else:
            (art / "zarr.json").write_bytes(b"\0" * (art / "zarr.json").stat().st_size)
            array = "<root>"
        damaged_arrays[name] = array
    states = {st.name: st for st in Session(tiny["cfg"]).status()}
    for name, array in damaged_arrays.items():
        assert states[name].state == "damaged" and f"damaged: {array} (" in states[name].reasons[0], states[name]
    cheap = ["depth", "confidence", "backproject", "vote", "assign", "fuse", "render", "evaluate", "report"]
    for name in s.graph.names:
        if name not in cheap:
            art = s.store.artifact_path(name, s.plan[name].key)
            shutil.rmtree(art)
            shutil.copytree(backup / name, art)
    healed = Session(tiny["cfg"]).run()
    assert healed.ran == cheap
    s = Session(tiny["cfg"])
    assert {st.state for st in s.status()} == {"fresh"}
    assert all(not damages for _, _, damages in s.verify())
    for name in cheap:
        assert len(list(s.store.stage_dir(name).glob(".damaged-*.zarr"))) == 1

"""The whole graph on a small synthetic room, through the runner, as a user runs it.

A tiny CPU path of every stage (STYLE.md): few views, low resolution, few iterations. It checks
the artifacts chain, the published files exist, and the method's claims hold in direction.
"""

import json

import pytest

from pipeline.runner import Session

TINY = """
name: tiny
scene: {format: synthetic, width: 128, height: 96, num_views: 24, test_every: 6}
splat_rgb: {iterations: 500, max_gaussians: 20000}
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

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import ConfigError
from pipeline.runner import RunError, Session

from toy import make_package

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def toy(tmp_path, monkeypatch):
    pkg = make_package(tmp_path / "pkgs")
    cfg = tmp_path / "toy.yaml"
    cfg.write_text("name: toy\nscene:\n  n: 3\n")
    monkeypatch.setenv("ECONSG_STAGES", pkg)
    monkeypatch.setenv("ECONSG_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("ECONSG_OUTPUTS", str(tmp_path / "outputs"))
    return dict(pkg=pkg, cfg=cfg, root=tmp_path, src=tmp_path / "pkgs" / pkg)


def test_first_run_runs_all_then_everything_is_cached(toy):
    r1 = Session(toy["cfg"]).run()
    assert r1.ran == ["ingest", "double", "total"]
    r2 = Session(toy["cfg"]).run()
    assert r2.ran == []
    s = Session(toy["cfg"])
    assert [st.state for st in s.status()] == ["fresh"] * 3
    art = s.open_latest("total")
    assert art.attrs["total"] == pytest.approx((0 + 1 + 2) * 2.0 * 6)
    assert art.attrs["duration_s"] >= 0 and art.attrs["peak_rss_gb"] > 0
    assert art.attrs["input_keys"] == {"double": s.plan["double"].key}
    assert "numpy" in art.attrs["libraries"]
    import platform
    assert art.attrs["cpu"].split()[0] == platform.machine()  # provenance: the vector level it ran with
    metrics = json.loads((toy["root"] / "outputs" / "toy" / "metrics.json").read_text())
    assert metrics == {"total": 36.0}
    frames = s.open_latest("double")["frames"]
    assert frames.chunks == (1, 2, 3) and frames.metadata.dimension_names == ("view", "y", "x")
    assert s.open_latest("ingest").strings("names") == ["a", "bb", "ccc"]


def test_status_says_when_an_artifact_was_made_on_another_vector_level(toy, monkeypatch):
    from pipeline import runner

    Session(toy["cfg"]).run()
    assert all(st.reasons == [] for st in Session(toy["cfg"]).status())
    here = runner.cpu_vector_level()
    monkeypatch.setattr(runner, "cpu_vector_level", lambda: "x86_64 some-other-level")
    notes = [st.reasons for st in Session(toy["cfg"]).status()]
    assert all(st.state == "fresh" for st in Session(toy["cfg"]).status())  # still fresh: not in the key
    assert all(len(n) == 1 and f"made on {here}" in n[0] and "x86_64 some-other-level" in n[0] for n in notes)


def test_published_files_come_back_from_the_cache(toy):
    Session(toy["cfg"]).run()
    target = toy["root"] / "outputs" / "toy" / "metrics.json"
    target.unlink()
    assert Session(toy["cfg"]).run().ran == []
    assert json.loads(target.read_text()) == {"total": 36.0}


def test_param_change_makes_stage_and_descendants_stale_with_reasons(toy):
    Session(toy["cfg"]).run()
    s = Session(toy["cfg"], ["double.factor=3"])
    states = {st.name: st for st in s.status()}
    assert states["ingest"].state == "fresh"
    assert states["double"].state == "stale"
    assert "params changed: double.factor 2.0 -> 3.0" in states["double"].reasons
    assert states["total"].reasons == ["input double changed"]
    assert s.run().ran == ["double", "total"]


def test_comment_edit_keeps_fresh_code_edit_makes_stale(toy):
    Session(toy["cfg"]).run()
    path = toy["src"] / "double.py"
    text = path.read_text()
    path.write_text("# a new comment\n" + text.replace('"""Double them."""', '"""Double them, with care."""'))
    assert [st.state for st in Session(toy["cfg"]).status()] == ["fresh"] * 3
    path.write_text(text.replace("x * params.factor", "x * params.factor + 0"))
    states = {st.name: st for st in Session(toy["cfg"]).status()}
    assert states["ingest"].state == "fresh"
    assert states["double"].state == "stale"
    assert any(r.endswith("/double.py changed") for r in states["double"].reasons), states["double"].reasons
    assert states["total"].state == "stale"


def test_raw_input_content_enters_the_key_but_not_the_path(toy):
    data = toy["root"] / "data.txt"
    data.write_text("10")
    cfg = toy["cfg"]
    cfg.write_text(f"name: toy\nscene:\n  n: 3\n  path: {data}\n")
    k1 = Session(cfg).plan["ingest"].key
    other = toy["root"] / "elsewhere.txt"
    other.write_text("10")
    cfg.write_text(f"name: toy\nscene:\n  n: 3\n  path: {other}\n")
    assert Session(cfg).plan["ingest"].key == k1
    time.sleep(0.01)
    other.write_text("11")
    assert Session(cfg).plan["ingest"].key != k1


def test_only_needs_cached_inputs_and_until_stops(toy):
    with pytest.raises(RunError, match="input ingest is missing"):
        Session(toy["cfg"]).run(only="double")
    r = Session(toy["cfg"]).run(until="double")
    assert r.ran == ["ingest", "double"]
    assert Session(toy["cfg"]).run(only="total").ran == ["total"]


def test_force_reruns_stage_and_descendants(toy):
    Session(toy["cfg"]).run()
    assert Session(toy["cfg"]).run(force=["double"]).ran == ["double", "total"]


def test_stage_error_writes_no_artifact(toy):
    with pytest.raises(RunError, match="scene.fail: asked to fail"):
        Session(toy["cfg"], ["scene.fail=true"]).run()
    assert not list((toy["root"] / "cache" / "toy").glob("ingest/*.zarr"))


def test_bad_config_keys_and_types_are_clear_errors(toy):
    with pytest.raises(ConfigError, match=r"unknown key scene\.nn; valid keys of scene: n, scale, path, fail"):
        Session(toy["cfg"], ["scene.nn=3"])
    with pytest.raises(ConfigError, match=r"double\.factor: expected a number, got 'big'"):
        Session(toy["cfg"], ["double.factor=big"])
    with pytest.raises(ConfigError, match="unknown section 'doubel'"):
        Session(toy["cfg"], ["doubel.factor=1"])
    with pytest.raises(ConfigError, match="scene.n: expected an integer"):
        Session(toy["cfg"], ["scene.n=1.5"])


def _spawn(toy, *args):
    env = {**os.environ, "PYTHONPATH": f"{toy['root'] / 'pkgs'}:{ROOT}"}
    return subprocess.Popen([sys.executable, "-m", "pipeline.cli", "run", str(toy["cfg"]), "-q", *args],
                            env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(path: Path, timeout: float = 60) -> None:
    t0 = time.time()
    while not path.exists():
        if time.time() - t0 > timeout:
            raise TimeoutError(path)
        time.sleep(0.05)


def test_sigkill_mid_stage_leaves_no_artifact_and_next_run_completes(toy, monkeypatch):
    marker = toy["root"] / "started"
    monkeypatch.setenv("TOY_MARKER", str(marker))
    p = _spawn(toy, "--set", "total.sleep_s=30")
    _wait_for(marker)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert not list((toy["root"] / "cache" / "toy" / "total").glob("*.zarr"))
    r = Session(toy["cfg"], ["total.sleep_s=30"])
    assert {st.name: st.state for st in r.status()}["total"] == "missing"
    monkeypatch.delenv("TOY_MARKER")
    assert Session(toy["cfg"]).run().ran == ["total"]


def test_second_run_on_same_scene_waits_or_fails_with_no_wait(toy, monkeypatch):
    marker = toy["root"] / "started"
    monkeypatch.setenv("TOY_MARKER", str(marker))
    p = _spawn(toy, "--set", "total.sleep_s=3")
    try:
        _wait_for(marker)
        monkeypatch.delenv("TOY_MARKER")
        with pytest.raises(RunError, match="is being run by pid"):
            Session(toy["cfg"], ["total.sleep_s=3"]).run(wait=False)
        # waiting: returns once the first run is done, finding everything cached
        assert Session(toy["cfg"], ["total.sleep_s=3"]).run(wait=True).ran == []
    finally:
        p.wait(timeout=60)
    assert p.returncode == 0, p.stderr.read()


def test_a_cached_run_republishes_files_another_artifact_overwrote(toy):
    Session(toy["cfg"]).run()
    target = toy["root"] / "outputs" / "toy" / "metrics.json"
    assert Session(toy["cfg"], ["double.factor=3"]).run().ran == ["double", "total"]
    assert json.loads(target.read_text()) == {"total": 54.0}
    # back to the defaults: every stage is cached, and the published file is the default's again
    assert Session(toy["cfg"]).run().ran == []
    assert json.loads(target.read_text()) == {"total": 36.0}
    before = target.stat().st_mtime_ns
    assert Session(toy["cfg"]).run().ran == []
    assert target.stat().st_mtime_ns == before  # already the right one: not rewritten


def test_status_says_when_a_fresh_artifact_is_not_bit_reproducible(toy):
    import json

    s = Session(toy["cfg"])
    s.run()
    key = s.plan["double"].key
    root_meta = s.store.artifact_path("double", key) / "zarr.json"
    meta = json.loads(root_meta.read_text())
    meta["attributes"]["reproducible"] = False
    root_meta.write_text(json.dumps(meta))
    # rewrite the manifest's record of the root metadata, as a CUDA run would have written it
    from pipeline.integrity import LocalFiles, write_manifest

    write_manifest(LocalFiles(s.store.artifact_path("double", key)))
    st = {x.name: x for x in Session(toy["cfg"]).status()}
    assert st["double"].state == "fresh" and "not bit-reproducible" in st["double"].reasons[0]
    assert st["ingest"].reasons == []

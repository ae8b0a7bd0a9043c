from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pipeline.cli import app

from toy import make_package

runner = CliRunner()


@pytest.fixture
def toy(tmp_path, monkeypatch):
    pkg = make_package(tmp_path / "pkgs")
    cfg = tmp_path / "toy.yaml"
    cfg.write_text("name: toy\nscene:\n  n: 3\n")
    monkeypatch.setenv("ECONSG_STAGES", pkg)
    monkeypatch.setenv("ECONSG_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("ECONSG_OUTPUTS", str(tmp_path / "outputs"))
    return dict(cfg=str(cfg), root=tmp_path)


def test_run_twice_says_cached_and_prints_closing_table(toy):
    r = runner.invoke(app, ["run", toy["cfg"], "-q"])
    assert r.exit_code == 0, r.output
    assert "ran" in r.stdout and "total" in r.stdout
    r = runner.invoke(app, ["run", toy["cfg"]])
    assert r.exit_code == 0
    assert "all 3 stages are cached" in r.output
    assert "outputs: " in r.output and "toy/metrics.json" in r.output
    assert [l.split()[1] for l in r.stdout.splitlines()[2:]] == ["cached"] * 3


def test_status_names_the_reason(toy):
    runner.invoke(app, ["run", toy["cfg"], "-q"])
    r = runner.invoke(app, ["status", toy["cfg"], "--set", "double.factor=5"])
    assert r.exit_code == 0
    assert "params changed: double.factor 2.0 -> 5.0" in r.stdout
    assert "input double changed" in r.stdout


def test_bad_override_exits_2_with_valid_keys(toy):
    r = runner.invoke(app, ["run", toy["cfg"], "--set", "double.fator=5"])
    assert r.exit_code == 2
    assert "valid keys of double: factor" in r.output


def test_stage_error_exits_1_and_names_key(toy):
    r = runner.invoke(app, ["run", toy["cfg"], "-q", "--set", "scene.fail=true"])
    assert r.exit_code == 1
    assert "scene.fail: asked to fail" in r.output


def test_dag_text_and_mermaid(toy):
    r = runner.invoke(app, ["dag", "--mermaid"])
    assert r.exit_code == 0
    assert "ingest --> double" in r.stdout and "double --> total" in r.stdout
    r = runner.invoke(app, ["dag"])
    assert "later" in r.stdout and "not written yet" in r.stdout


def test_show_tree_stats_and_png(toy, tmp_path):
    runner.invoke(app, ["run", toy["cfg"], "-q"])
    r = runner.invoke(app, ["show", toy["cfg"], "double"])
    assert r.exit_code == 0, r.output
    assert "frames: shape (3, 2, 3) float32 chunks (1, 2, 3) dims ('view', 'y', 'x')" in r.stdout
    assert "min 0  max 4  mean 2" in r.stdout
    png = tmp_path / "f.png"
    r = runner.invoke(app, ["show", toy["cfg"], "double", "frames", "--png", "--out", str(png)])
    assert r.exit_code == 0, r.output
    from PIL import Image

    img = np.asarray(Image.open(png))
    assert img.ndim == 3 and img.shape[2] == 3 and img.std() > 0
    r = runner.invoke(app, ["show", toy["cfg"], "double", "nope"])
    assert r.exit_code == 2 and "has no array 'nope'" in r.output


def test_show_missing_stage_says_what_to_run(toy):
    r = runner.invoke(app, ["show", toy["cfg"], "total"])
    assert r.exit_code == 1
    assert "--until total" in r.output


def test_gc_removes_only_unreferenced(toy):
    runner.invoke(app, ["run", toy["cfg"], "-q"])
    runner.invoke(app, ["run", toy["cfg"], "-q", "--set", "double.factor=3"])
    r = runner.invoke(app, ["gc", "--dry-run"])
    assert "would free" in r.stdout and "in 2 artifacts" in r.stdout
    r = runner.invoke(app, ["gc"])
    assert "in 2 artifacts" in r.stdout
    r = runner.invoke(app, ["run", toy["cfg"], "--set", "double.factor=3"])
    assert "all 3 stages are cached" in r.output


def test_params_lists_docs(toy):
    r = runner.invoke(app, ["params", toy["cfg"], "double"])
    assert r.exit_code == 0
    assert "double.factor: float = 2.0" in r.stdout and "The factor." in r.stdout


def test_help_everywhere():
    for cmd in ([], ["run"], ["status"], ["show"], ["gc"], ["dag"], ["params"]):
        r = runner.invoke(app, cmd + ["--help"])
        assert r.exit_code == 0 and "Usage" in r.stdout

"""Every param is checked when the config loads: a bad value anywhere fails before any stage runs,
naming the key, and writes nothing."""

from __future__ import annotations

import dataclasses
import typing

import pytest

from pipeline.config import ConfigError, declared_rules
from pipeline.graph import Graph
from pipeline.runner import Session

ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]
DEMO = ROOT / "configs" / "demo.yaml"


def _blocks(graph):
    """(key prefix, Params class, module) of every stage and of every block nested in its Params."""
    for name, spec in graph.stages.items():
        todo = [(graph.project.section(name), spec.params_cls, spec.module)]
        while todo:
            prefix, cls, module = todo.pop()
            yield prefix, cls, module
            hints = typing.get_type_hints(cls)
            for f in dataclasses.fields(cls):
                if dataclasses.is_dataclass(hints[f.name]):
                    todo.append((f"{prefix}.{f.name}", hints[f.name], None))


def _bad_values(graph):
    """(override, key) for one out-of-range, non-finite or unknown-choice value of every rule."""
    for section, cls, module in _blocks(graph):
        rules = declared_rules(cls, module)
        hints = typing.get_type_hints(cls)
        for field, rule in rules.items():
            key = f"{section}.{field}"
            if "choices" in rule:
                yield f"{key}=no-such-choice", key
            if "range" in rule:
                lo, hi, lo_open, hi_open = rule["range"]
                if lo is not None:
                    yield f"{key}={lo - 1 if hints[field] is int else lo - 0.5}", key
                if hi is not None:
                    yield f"{key}={hi + 1 if hints[field] is int else hi + 0.5}", key
        for f in dataclasses.fields(cls):
            if hints[f.name] is float:
                yield f"{section}.{f.name}=.nan", f"{section}.{f.name}"


def test_every_stage_declares_rules_and_each_rule_refuses_a_bad_value(tmp_path, monkeypatch):
    monkeypatch.setenv("ECONSG_CACHE", str(tmp_path / "cache"))
    graph = Graph.load("econsg")
    cases = list(_bad_values(graph))
    assert len(cases) > 150
    assert all(declared_rules(cls, module) for _, cls, module in _blocks(graph))
    assert {"splat_rgb.train", "features.simulated", "features.simulated_v2"} <= {p for p, _, _ in _blocks(graph)}
    for override, key in cases:
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            Session(DEMO, [override])
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").rglob("*.zarr"))


def test_defaults_pass_and_nested_overrides_reach_their_field():
    s = Session(DEMO, ["confidence.tau1=0.5"])
    assert s.params["confidence"].tau1 == 0.5


def test_latent_dims_rule_matches_the_autoencoder():
    from semantic.autoencoder import LATENT_DIMS
    from stages import autoencoder

    assert autoencoder.RANGES["latent_dim"]["choices"] == LATENT_DIMS


def test_bad_value_exits_2_within_seconds_without_writing(tmp_path):
    import os
    import subprocess
    import sys
    env = {**os.environ, "ECONSG_CACHE": str(tmp_path / "c"), "ECONSG_OUTPUTS": str(tmp_path / "o")}
    res = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(DEMO), "--set", "render.text_encoder=nope"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "render.text_encoder" in res.stderr and "Traceback" not in res.stderr
    assert not any((tmp_path / "c").rglob("*.zarr")) if (tmp_path / "c").exists() else True

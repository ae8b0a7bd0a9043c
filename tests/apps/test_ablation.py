import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from apps import ablation
from pipeline.runner import RunError, RunResult, StageResult
from pipeline.stage import ArtifactView, Context, Inputs, memory_artifact
from stages import evaluate, report
from tests.stages import _eval_scene as scene

STAGES = ["ingest", "features", "assign", "splat_rgb", "splat_semantic", "render", "evaluate"]
KNOBS = dict(ablation.KNOBS, crr_off=["assign.mode=raw"], crr_without_step_a=["confidence.tau1=0.0"],
             crr_without_step_d=["prompt.backend=none"])
# the mIoU each fake row scores, keyed by its first override
MIOU = {"assign.mode=raw": 0.30, "confidence.tau1=0.0": 0.50, "prompt.backend=none": 0.60,
        "autoencoder.latent_dim=16": 0.705, "autoencoder.latent_dim=32": 0.71,
        "autoencoder.mode=2d": 0.55, None: 0.70}
CHANGED = {"assign.mode=raw": "assign", "confidence.tau1=0.0": "confidence", "prompt.backend=none": "prompt",
           "autoencoder.latent_dim=16": "autoencoder", "autoencoder.latent_dim=32": "autoencoder",
           "autoencoder.mode=2d": "autoencoder"}


class FakeRunner:
    """Stands in for pipeline.api: rows rerun from the stage their override changes."""

    def __init__(self, out_dir: Path):
        self.out_dir = out_dir
        self.calls = []
        arts = scene.upstream()
        out = evaluate.run(evaluate.Params(), Inputs(arts), Context())
        # as the runner stores published files
        out.add("published__metrics.json", np.frombuffer(out.files["metrics.json"], np.uint8), ("byte",))
        arts["evaluate"] = memory_artifact("evaluate", out)
        self.arts = arts

    def session(self, config):
        graph = SimpleNamespace(ancestors=lambda name: STAGES)
        return SimpleNamespace(outputs_dir=self.out_dir, scene="demo", graph=graph,
                               params={"report": report.Params(max_test_views=1, train_views_shown=1)})

    def run(self, config, overrides, until=None, variant="", progress=True):
        self.calls.append((tuple(overrides), until, variant))
        if "splat_semantic.latent_mode=full" in overrides:
            raise RunError("stage splat_semantic failed: estimated 40.0 GB per step exceeds splat_semantic.max_memory_gb = 16")
        first = overrides[0] if overrides else None
        start = STAGES.index(CHANGED[first]) if first in CHANGED and CHANGED[first] in STAGES else len(STAGES) - 3
        names = STAGES + (["report"] if until == "report" else [])
        return RunResult("demo", [StageResult(n, "ran" if i >= start and overrides else "cached", 0.1, "k")
                                  for i, n in enumerate(names)])

    def open_latest(self, config, stage, overrides=()):
        art = self.arts[stage]
        if stage != "evaluate":
            return art
        first = overrides[0] if overrides else None
        timings = {"autoencoder": 2.0, "splat_semantic": 10.0 if first != "autoencoder.latent_dim=32" else 14.0,
                   "render": 0.5}
        attrs = dict(art.attrs, miou=MIOU[first], macc=MIOU[first] + 0.1, timings_s=timings, render_ms=4.0)
        return ArtifactView("evaluate", "k", {n: art[n] for n in art.names()}, attrs)


def test_rows_table_checks_and_files(tmp_path):
    runner = FakeRunner(tmp_path)
    logs = []
    results = ablation.run_ablation("configs/demo.yaml", knobs=KNOBS, runner=runner, progress=False, log=logs.append)
    by = {r.name: r for r in results}
    assert by["no autoencoder (field at the VLM's D)"].status == "out of memory"
    assert by["w/o CRR"].miou == 0.30 and by["w/o CRR"].train_s == 12.0 and by["w/o CRR"].query_ms == 4.0
    # the full row runs last, through report, on the plain pointers; the others on their own variants
    assert runner.calls[-1] == ((), "report", "")
    assert all(v.startswith("ablation-") for _, _, v in runner.calls[:-1])
    md = (tmp_path / "ablation.md").read_text()
    assert "| Table 5 | w/o CRR | 30.0 | 40.0 |" in md
    assert "Table 5 ordering (w/o CRR < w/o a < w/o d < full): holds" in md
    assert "within 2 mIoU points: holds (spread 1.00 points)" in md
    assert "no autoencoder runs out of memory" in md
    # a row reruns only what its override changes; the full row after `make scene` reruns nothing
    assert "| assign, splat_rgb, splat_semantic, render, evaluate |" in md
    assert "nothing (all cached)" in md
    data = json.loads((tmp_path / "ablation.json").read_text())
    assert [r["name"] for r in data["rows"]] == [r.name for r in ablation.ROWS]
    page = (tmp_path / "report.html").read_text()
    assert "<h2>Ablation</h2>" in page and "w. CRR (w/o step d)" in page
    assert json.loads((tmp_path / "metrics.json").read_text())["miou"] == pytest.approx(0.89, abs=0.01)
    assert md in logs[-2]


def test_unset_knob_is_reported_not_run(tmp_path):
    runner = FakeRunner(tmp_path)
    knobs = dict(ablation.KNOBS, crr_off=None)
    results = ablation.run_ablation("c.yaml", rows=ablation.ROWS[:1] + ablation.ROWS[-1:], knobs=knobs,
                                    runner=runner, progress=False, log=lambda m: None)
    assert results[0].status == "not configured" and "crr_off" in results[0].message
    assert len(runner.calls) == 1
    assert "Table 5 ordering: not checked" in (tmp_path / "ablation.md").read_text()


def test_row_table_names_known_knobs():
    for row in ablation.ROWS:
        assert all(k in ablation.KNOBS for k in row.knobs), row
    assert ablation.ROWS[-1].name == ablation.FULL_ROW and ablation.ROWS[-1].knobs == ()
    assert ablation.variant_name(ablation.ROWS[3]) == "ablation-d-16"


def test_every_knob_names_a_real_stage_param():
    import dataclasses
    import importlib

    from pipeline.config import parse_override

    for knob, overrides in ablation.KNOBS.items():
        for text in overrides or []:
            stage, param, value = parse_override(text)
            try:
                module = importlib.import_module(f"stages.{stage}")
            except ImportError as exc:
                pytest.skip(f"stages.{stage} cannot be imported yet: {exc}")
            fields = {f.name: f for f in dataclasses.fields(module.Params)}
            assert param in fields, f"KNOBS[{knob!r}]: {stage} has no param {param!r}"
            assert type(value) is type(fields[param].default), (knob, text)

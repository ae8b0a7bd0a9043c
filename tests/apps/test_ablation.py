import json
from pathlib import Path

import pytest

from apps import ablation

TINY = """
name: tinyablation
scene: {format: synthetic, synthetic: {width: 128, height: 96, num_views: 24}, test_every: 6}
splat_rgb: {train: {iterations: 150, max_gaussians: 8000}, init_depth_points: 8000}
autoencoder: {epochs: 10, min_steps: 0}
splat_semantic: {iterations: 60}
"""
REAL_ROWS = (ablation.ROWS[0], ablation.ROWS[2], ablation.ROWS[-1])  # w/o CRR, w/o step d, full


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    """A real tiny ablation: three rows through the runner on a small synthetic room."""
    import os

    root = tmp_path_factory.mktemp("ablation")
    cfg = root / "tinyablation.yaml"
    cfg.write_text(TINY)
    old = {k: os.environ.get(k) for k in ("ECONSG_CACHE", "ECONSG_OUTPUTS")}
    os.environ["ECONSG_CACHE"] = str(root / "cache")
    os.environ["ECONSG_OUTPUTS"] = str(root / "outputs")
    logs = []
    results = ablation.run_ablation(cfg, rows=REAL_ROWS, progress=False, log=logs.append)
    yield dict(cfg=cfg, root=root, results=results, logs=logs)
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.mark.slow
def test_real_rows_table_checks_and_files(real):
    by = {r.name: r for r in real["results"]}
    assert [r.status for r in real["results"]] == ["ok", "ok", "ok"], [(r.name, r.message) for r in real["results"]]
    wo, wo_d, full = by["w/o CRR"], by["w. CRR (w/o step d)"], by[ablation.FULL_ROW]
    for r in (wo, wo_d, full):
        assert 0.0 < r.miou <= 1.0 and 0.0 < r.macc <= 1.0 and r.latent_dim == 6
        assert r.train_s > 0 and r.query_ms > 0
    # rows rerun only what their override changes: the first row runs every stage, w/o step d starts
    # at prompt, the full row at assign; geometry is fitted once, by the first row
    assert wo.ran[:3] == ["ingest", "sfm", "splat_rgb"] and "assign" in wo.ran and wo.cached == []
    assert wo_d.ran[0] == "prompt" and "splat_rgb" in wo_d.cached and "features" in wo_d.cached
    assert "assign" in full.ran and "report" in full.ran and "splat_rgb" in full.cached
    # the three rows' 3D results are different fits, not one number copied
    assert len({round(r.miou, 6) for r in (wo, wo_d, full)}) == 3
    out = real["root"] / "outputs" / "tinyablation"
    md = (out / "ablation.md").read_text()
    assert f"| Table 5 | w/o CRR | {100 * wo.miou:.1f} | {100 * wo.macc:.1f} |" in md
    assert "Table 5 ordering: not checked (rows missing: w. CRR (w/o step a))" in md
    data = json.loads((out / "ablation.json").read_text())
    assert [r["name"] for r in data["rows"]] == [r.name for r in REAL_ROWS]
    assert json.loads((out / "metrics.json").read_text())["miou"] == pytest.approx(full.miou)
    assert "<h2>Ablation</h2>" in (out / "report.html").read_text()
    assert md in real["logs"][-2]


@pytest.mark.slow
def test_real_rerun_reruns_nothing_and_unset_knob_is_reported(real):
    knobs = dict(ablation.KNOBS, crr_off=None)
    results = ablation.run_ablation(real["cfg"], rows=REAL_ROWS[:1] + REAL_ROWS[-1:], knobs=knobs,
                                    progress=False, log=lambda m: None)
    assert results[0].status == "not configured" and "crr_off" in results[0].message
    assert results[1].status == "ok" and results[1].ran == [] and "splat_semantic" in results[1].cached
    assert results[1].miou == pytest.approx(real["results"][-1].miou)
    assert "Table 5 ordering: not checked" in (real["root"] / "outputs" / "tinyablation" / "ablation.md").read_text()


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

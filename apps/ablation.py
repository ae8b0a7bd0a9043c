"""`make ablation SCENE=<name>`: the paper's ablations on one scene, sharing every cached stage.

Rows of Table 5 (w/o CRR, w/o step a, w/o step d, full) and Table 4 (latent d = 6 / 16 / 32, no
autoencoder), a LangSplat-like baseline, and w/o CRR / full with the paper's per-view labels in the
field's CE instead of our multi-view consensus labels (`splat_semantic.consensus_labels`). Each row is a set of `--set stage.param=value`
overrides on the scene config, run through the runner (`pipeline.api`), so a row reruns only the
stages its overrides change; the closing table says which ran. Rows go to `latest.<variant>`
pointers, and the full (default) row runs last with the plain pointers, so `outputs/<scene>/`
ends describing the default config. Written: `outputs/<scene>/ablation.md`, `ablation.json`, and
`report.html` regenerated with the table (`stages.report.build_report`).

Training time = the recorded durations of the stages that fit the semantics (TRAINING_STAGES);
query time = render's time per test view (`render_ms`) and the whole render stage's seconds.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

# Overrides per knob, each the param whose docstring names that ablation. None = not known: a row
# that needs it is listed as "not configured" instead of run.
KNOBS: dict[str, list[str] | None] = {
    "crr_off": ["assign.crr=false"],                  # Table 5 "w/o CRR": raw VLM labels and features
    "crr_without_step_a": ["confidence.enabled=false"],  # every pixel counts as confident
    "crr_without_step_d": ["prompt.enabled=false"],   # S = P, no prompter
    "latent_dim_6": ["autoencoder.latent_dim=6"],
    "latent_dim_16": ["autoencoder.latent_dim=16"],
    "latent_dim_32": ["autoencoder.latent_dim=32"],
    "no_autoencoder": ["splat_semantic.latent_mode=full"],
    "langsplat_like": ["autoencoder.mode=2d", "autoencoder.latent_dim=3"],
    # the same baseline given about econSG's autoencoder time on the demo (2 of 40 epochs: its 2D
    # training set has ~20x the rows of the 3D contextual space)
    "langsplat_like_same_time": ["autoencoder.mode=2d", "autoencoder.latent_dim=3", "autoencoder.epochs=2"],
    "consensus_off": ["splat_semantic.consensus_labels=false"],  # the paper's per-view Y in the field's CE
}
TRAINING_STAGES = ("autoencoder", "splat_semantic")


@dataclass(frozen=True)
class Row:
    table: str  # "Table 5", "Table 4", "baseline", or "Tables 4, 5" for the shared full row
    name: str
    knobs: tuple[str, ...]  # keys of KNOBS, applied in order


ROWS: tuple[Row, ...] = (
    Row("Table 5", "w/o CRR", ("crr_off",)),
    Row("Table 5", "w. CRR (w/o step a)", ("crr_without_step_a",)),
    Row("Table 5", "w. CRR (w/o step d)", ("crr_without_step_d",)),
    Row("Table 4", "d = 16", ("latent_dim_16",)),
    Row("Table 4", "d = 32", ("latent_dim_32",)),
    Row("Table 4", "no autoencoder (field at the VLM's D)", ("no_autoencoder",)),
    Row("baseline", "LangSplat-like (2D autoencoder, d = 3)", ("langsplat_like",)),
    Row("baseline", "LangSplat-like, econSG's autoencoder time (2 epochs)", ("langsplat_like_same_time",)),
    Row("per-view Y", "w/o CRR, per-view Y (no consensus labels)", ("crr_off", "consensus_off")),
    Row("per-view Y", "econSG, per-view Y (no consensus labels)", ("consensus_off",)),
    Row("Tables 4, 5", "full: econSG (CRR, d = 6)", ()),  # last: the published outputs are the default's
)
FULL_ROW = ROWS[-1].name


@dataclass
class RowResult:
    table: str
    name: str
    overrides: list[str]
    status: str  # "ok", "not configured", "failed", "out of memory"
    message: str = ""
    miou: float | None = None
    macc: float | None = None
    latent_dim: int | None = None
    train_s: float | None = None
    autoencoder_s: float | None = None
    query_ms: float | None = None
    render_s: float | None = None
    ran: list[str] = field(default_factory=list)
    cached: list[str] = field(default_factory=list)


def row_overrides(row: Row, knobs: Mapping[str, list[str] | None]) -> list[str] | None:
    """The row's overrides, or None when a knob it needs is not configured."""
    out: list[str] = []
    for k in row.knobs:
        if knobs.get(k) is None:
            return None
        out += list(knobs[k])
    return out


def variant_name(row: Row) -> str:
    if row.name == FULL_ROW:
        return ""
    slug = "".join(c if c.isalnum() else "-" for c in row.name.lower()).strip("-")
    return "ablation-" + "-".join(p for p in slug.split("-") if p)


def _is_oom(exc: BaseException) -> bool:
    text = f"{type(exc).__name__} {exc}".lower()
    return isinstance(exc, MemoryError) or "out of memory" in text or "max_memory_gb" in text or "memory" in text


def run_row(row: Row, config: Path, knobs: Mapping[str, list[str] | None], runner: Any,
            progress: bool) -> tuple[RowResult, Any]:
    """Run one row through `until="report"`; returns its result and its evaluate artifact."""
    overrides = row_overrides(row, knobs)
    if overrides is None:
        missing = [k for k in row.knobs if knobs.get(k) is None]
        return RowResult(row.table, row.name, [], "not configured",
                         f"KNOBS[{missing[0]!r}] in apps/ablation.py is not set"), None
    res = RowResult(row.table, row.name, overrides, "ok")
    try:
        result = runner.run(config, overrides, until="evaluate" if row.name != FULL_ROW else "report",
                            variant=variant_name(row), progress=progress)
        evaluation = runner.open_latest(config, "evaluate", overrides)
    except Exception as exc:  # a row that fails (or runs out of memory) is a finding, not a crash
        res.status = "out of memory" if _is_oom(exc) else "failed"
        res.message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return res, None
    res.ran = [r.name for r in result.results if r.action == "ran"]
    res.cached = [r.name for r in result.results if r.action == "cached"]
    a = evaluation.attrs
    timings = a.get("timings_s") or {}
    res.miou, res.macc = a.get("miou"), a.get("macc")
    res.latent_dim = a.get("latent_dim")
    if all(s in timings for s in TRAINING_STAGES):
        res.train_s = round(sum(float(timings[s]) for s in TRAINING_STAGES), 3)
    res.autoencoder_s = timings.get("autoencoder")
    res.render_s = timings.get("render")
    res.query_ms = a.get("render_ms")
    return res, evaluation


def _pct(v: float | None) -> str:
    return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * float(v):.1f}"


def _num(v: float | None, fmt: str = "{:.1f}") -> str:
    return "—" if v is None else fmt.format(float(v))


def markdown_table(results: Sequence[RowResult]) -> str:
    header = ["table", "row", "mIoU %", "mAcc %", "d", "train s", "query ms/view", "render s", "status",
              "ran this time", "overrides"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for r in results:
        status = r.status if not r.message else f"{r.status}: {r.message}"
        ran = ", ".join(r.ran) if r.ran else ("nothing (all cached)" if r.status == "ok" else "—")
        cells = [r.table, r.name, _pct(r.miou), _pct(r.macc), _num(r.latent_dim, "{:.0f}"), _num(r.train_s),
                 _num(r.query_ms, "{:.2f}"), _num(r.render_s, "{:.2f}"), status, ran,
                 " ".join(f"`{o}`" for o in r.overrides) or "(defaults)"]
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines) + "\n"


def paper_checks(results: Sequence[RowResult]) -> list[str]:
    """The paper's claims on these rows, each stated with its outcome (or why it cannot be checked)."""
    by = {r.name: r for r in results}
    ok = {n: r for n, r in by.items() if r.status == "ok" and r.miou is not None}
    lines = []
    t5 = ["w/o CRR", "w. CRR (w/o step a)", "w. CRR (w/o step d)", FULL_ROW]
    if all(n in ok for n in t5):
        vals = [ok[n].miou for n in t5]
        holds = all(a < b for a, b in zip(vals, vals[1:]))
        lines.append(f"Table 5 ordering (w/o CRR < w/o a < w/o d < full): {'holds' if holds else 'VIOLATED'} "
                     f"({' < '.join(_pct(v) for v in vals)})")
    else:
        lines.append("Table 5 ordering: not checked (rows missing: "
                     + ", ".join(n for n in t5 if n not in ok) + ")")
    pv = ["w/o CRR, per-view Y (no consensus labels)", "econSG, per-view Y (no consensus labels)"]
    if all(n in ok for n in pv):
        a, b = ok[pv[0]].miou, ok[pv[1]].miou
        lines.append(f"Table 5 with the paper's per-view Y (w/o CRR < full): {'holds' if a < b else 'VIOLATED'} "
                     f"({_pct(a)} < {_pct(b)})")
    for base in ("LangSplat-like (2D autoencoder, d = 3)", "LangSplat-like, econSG's autoencoder time (2 epochs)"):
        if base in ok and FULL_ROW in ok:
            a, b = ok[base], ok[FULL_ROW]
            lines.append(f"econSG at least as accurate as {base}: {'holds' if b.miou >= a.miou else 'VIOLATED'} "
                         f"({_pct(b.miou)} vs {_pct(a.miou)}; autoencoder {_num(b.autoencoder_s)} s vs {_num(a.autoencoder_s)} s)")
    t4 = [FULL_ROW, "d = 16", "d = 32"]
    if all(n in ok for n in t4):
        vals = [100 * ok[n].miou for n in t4]
        spread = max(vals) - min(vals)
        lines.append(f"Table 4: d = 6 / 16 / 32 within 2 mIoU points: {'holds' if spread <= 2 else 'VIOLATED'} "
                     f"(spread {spread:.2f} points)")
    else:
        lines.append("Table 4 spread: not checked (rows missing)")
    no_ae, full = by.get("no autoencoder (field at the VLM's D)"), ok.get(FULL_ROW)
    if no_ae is not None and no_ae.status == "out of memory":
        lines.append("Table 4: no autoencoder runs out of memory (as in the paper)")
    elif no_ae is not None and no_ae.status == "ok" and full is not None and no_ae.train_s and full.train_s:
        slower = no_ae.train_s > full.train_s
        lines.append(f"Table 4: no autoencoder trains slower: {'holds' if slower else 'VIOLATED'} "
                     f"({no_ae.train_s:.1f} s vs {full.train_s:.1f} s)")
    else:
        lines.append("Table 4 no-autoencoder cost: not checked")
    return lines


def regenerate_report(config: Path, runner: Any, markdown: str, full: RowResult, out_dir: Path) -> Path:
    """Rewrite report.html (with the ablation table) and metrics.json from the default config's artifacts."""
    from pipeline.stage import Inputs
    from stages import report

    session = runner.session(config)
    names = list(session.graph.ancestors("report"))
    opened = {n: runner.open_latest(config, n) for n in names}
    arts = Inputs({n: opened[n] for n in report.INPUTS if n in opened}, reader="report",
                  provenance={n: a.attrs for n, a in opened.items()}, declared=report.INPUTS)
    page = report.build_report(arts, session.params["report"], ablation_markdown=markdown, scene=session.scene)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "report.html").write_text(page, encoding="utf-8")
    evaluation = arts["evaluate"]
    if "published__metrics.json" in evaluation:
        (out_dir / "metrics.json").write_bytes(evaluation.np("published__metrics.json").tobytes())
    return out_dir / "report.html"


def run_ablation(config: Path | str, rows: Sequence[Row] = ROWS, knobs: Mapping[str, list[str] | None] = KNOBS,
                 runner: Any = None, progress: bool = True, log=print) -> list[RowResult]:
    """Run every row, write ablation.md / ablation.json / report.html, print the table."""
    if runner is None:
        from pipeline import api as runner
    config = Path(config)
    session = runner.session(config)
    out_dir = Path(session.outputs_dir)
    results = []
    for i, row in enumerate(rows):
        log(f"[ablation {i + 1}/{len(rows)}] {row.table}: {row.name}")
        res, _ = run_row(row, config, knobs, runner, progress)
        if res.status != "ok":
            log(f"  {res.status}: {res.message}")
        results.append(res)
    markdown = (f"# Ablation on {session.scene}\n\n" + markdown_table(results) + "\n"
                + "\n".join(f"- {line}" for line in paper_checks(results)) + "\n")
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "ablation.md").write_text(markdown, encoding="utf-8")
    (out_dir / "ablation.json").write_text(json.dumps({"scene": session.scene, "rows": [asdict(r) for r in results],
                                                       "checks": paper_checks(results)}, indent=2) + "\n")
    full = next((r for r in results if r.name == FULL_ROW and r.status == "ok"), None)
    if full is not None:
        regenerate_report(config, runner, markdown, full, out_dir)
    log(markdown)
    log(f"wrote {out_dir / 'ablation.md'}, {out_dir / 'ablation.json'}"
        + (f", {out_dir / 'report.html'}" if full is not None else " (report not regenerated: the full row failed)"))
    return results


def suite_rows(rows: Sequence[Row] = ROWS, knobs: Mapping[str, list[str] | None] = KNOBS) -> list:
    """The configured rows as suite rows (pipeline/suite.py): overrides, `until`, pointer variant."""
    from pipeline.suite import SuiteRow

    out = []
    for row in rows:
        overrides = row_overrides(row, knobs)
        if overrides is not None:
            out.append(SuiteRow(row.name, overrides, "evaluate" if row.name != FULL_ROW else "report",
                                None, variant_name(row)))
    return out


def prerun_on_executor(config: Path, rows: Sequence[Row], scheduler: str | None, progress: bool = True) -> int:
    """Every row's stale stages as one Dask suite (a stage several rows share runs once); the
    local pass after it then finds them cached. Returns how many stages failed."""
    from pipeline.executors import DaskExecutor
    from pipeline.progress import ProgressUI
    from pipeline.runner import Session
    from pipeline.suite import Suite, jobs

    ex = DaskExecutor(scheduler=scheduler)
    try:
        result = ex.run(jobs(Suite(None, [config], suite_rows(rows)), lambda c, o: Session(c, o)),
                        ProgressUI(enabled=progress))
    finally:
        ex.close()
    print(result.table())
    return len(result.failed)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m apps.ablation", description=__doc__.split("\n\n")[0])
    parser.add_argument("config", help="a scene config (configs/demo.yaml) or a scene name (demo)")
    parser.add_argument("--rows", default="", help="comma-separated substrings: run only matching rows (the full row always runs)")
    parser.add_argument("--quiet", action="store_true", help="no progress display")
    parser.add_argument("--executor", default="local", choices=("local", "dask"),
                        help="dask: run every row's stale stages as one suite on Dask first (shared keys once)")
    parser.add_argument("--scheduler", default=None, help="a running Dask scheduler (implies --executor dask)")
    parser.add_argument("--write-suite", default=None, metavar="FILE",
                        help="write the rows as a suite file for `econsg run --suite FILE` and stop")
    args = parser.parse_args(argv)
    config = Path(args.config)
    if not config.suffix:
        config = Path("configs") / f"{args.config}.yaml"
    if not config.exists():
        print(f"error: config {config} not found", file=sys.stderr)
        return 2
    rows = ROWS
    if args.rows:
        wanted = [w.strip().lower() for w in args.rows.split(",") if w.strip()]
        rows = tuple(r for r in ROWS if r.name == FULL_ROW or any(w in r.name.lower() for w in wanted))
    if args.write_suite:
        from pipeline.suite import dump_suite

        Path(args.write_suite).write_text(dump_suite([config], suite_rows(rows)), encoding="utf-8")
        print(f"wrote {args.write_suite}: {len(rows)} rows of {config}")
        return 0
    if args.executor == "dask" or args.scheduler:
        failed = prerun_on_executor(config, rows, args.scheduler, progress=not args.quiet)
        if failed:
            print(f"{failed} stage(s) failed on Dask; their rows are reported by the local pass below",
                  file=sys.stderr)
    results = run_ablation(config, rows, progress=not args.quiet)
    return 0 if any(r.name == FULL_ROW and r.status == "ok" for r in results) else 1


def register(app) -> None:
    """`econsg ablation CONFIG`."""

    @app.command("ablation")
    def ablation_command(config: Path, rows: str = "", quiet: bool = False) -> None:
        """Run the paper's ablation rows on a scene and write outputs/<scene>/ablation.md."""
        code = main([str(config)] + (["--rows", rows] if rows else []) + (["--quiet"] if quiet else []))
        if code:
            raise SystemExit(code)


if __name__ == "__main__":
    sys.exit(main())

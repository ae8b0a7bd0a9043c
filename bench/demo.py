"""The cold demo (`make scene` without setup): the whole graph of configs/demo.yaml in an empty cache,
as a fresh `econsg run` subprocess, once with the default stages side by side (`-j 2`) and once one
at a time (`-j 1`). Wall seconds from outside the process, CPU seconds (user + sys of the child),
and the novel-view PSNR and mIoU its metrics.json says. Issue 14's targets: <= 90 s wall, PSNR
>= 28 dB, mIoU unchanged. `ECONSG_BENCH_DEMO_JOBS` (default "2,1") lists the job counts to run;
`ECONSG_BENCH_DEMO_CONFIG` another config.

- `demo_cold_s`, `demo_cold_cpu_s`: wall and CPU seconds with the default `-j 2`.
- `demo_cold_serial_s`, `demo_cold_serial_cpu_s`: the same with `-j 1`.
- `demo_psnr_db`, `demo_miou`: from the `-j 2` run's metrics.json (the `-j 1` run must give the
  same figures: the arrays do not depend on the job count; a difference fails the benchmark).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CONFIG = Path(os.environ.get("ECONSG_BENCH_DEMO_CONFIG", "configs/demo.yaml"))


def cold_run(jobs: int, config: Path = CONFIG) -> tuple[float, float, dict]:
    """(wall s, child CPU s, metrics.json) of one cold run in a fresh temporary cache."""
    with tempfile.TemporaryDirectory(prefix="econsg-bench-demo-") as tmp:
        env = {**os.environ, "ECONSG_CACHE": f"{tmp}/cache", "ECONSG_OUTPUTS": f"{tmp}/outputs"}
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        res = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(config), "-q", "-j", str(jobs)],
                             env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if res.returncode != 0:
            raise RuntimeError(f"econsg run {config} -j {jobs} failed ({res.returncode}): {res.stderr.strip()[-400:]}")
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        name = next(p for p in Path(tmp, "outputs").iterdir() if p.is_dir())
        metrics = json.loads((name / "metrics.json").read_text())
    return wall, cpu, metrics


def run() -> list[tuple[str, float, str]]:
    jobs = [int(j) for j in os.environ.get("ECONSG_BENCH_DEMO_JOBS", "2,1").split(",") if j.strip()]
    rows: list[tuple[str, float, str]] = []
    seen: dict[str, float] | None = None
    for j in jobs:
        wall, cpu, metrics = cold_run(j)
        figures = {k: metrics[k] for k in ("psnr", "miou") if k in metrics}
        print(f"  demo -j {j}: {wall:.1f} s wall, {cpu:.1f} CPU-s, PSNR {figures.get('psnr', float('nan')):.2f} dB, "
              f"mIoU {figures.get('miou', float('nan')):.3f}", file=sys.stderr)
        if seen is not None and figures != seen:
            raise RuntimeError(f"-j {j} gave {figures}, another job count {seen}: the arrays must not depend on it")
        seen = figures
        tag = "demo_cold" if j == 2 else ("demo_cold_serial" if j == 1 else f"demo_cold_j{j}")
        rows += [(f"{tag}_s", wall, "s"), (f"{tag}_cpu_s", cpu, "s")]
        if j == jobs[0]:
            rows += [("demo_psnr_db", figures.get("psnr", float("nan")), "dB"),
                     ("demo_miou", figures.get("miou", float("nan")), "")]
    return rows

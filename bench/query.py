"""Query latency on the demo scene (configs/demo.yaml), measured only when its cache holds the
fitted scene (else skipped, with the reason printed). Run from the repository root, as `make bench`;
`ECONSG_BENCH_QUERY_CONFIG` names another config of the same scene.

- `query_warm_s`: median seconds of one query in one process after the scene and the text encoder
  are loaded (`apps.query.Querier.answer`: embed the text, score, select the Gaussians, write the
  PNGs of the test views), over a few texts. Target: < 1 s.
- `query_cold_s`: median wall seconds of a fresh `econsg query configs/demo.yaml sofa` subprocess,
  end to end (interpreter start, imports, opening the scene, loading the text encoder, the query).
  A one-shot query of the test views takes the torch-free path (apps.query.LightQuerier). Target: < 2 s.
- `query_cold_torch_s`: the same with `ECONSG_QUERY_TORCH=1`, the torch + transformers path every
  query took before (and interactive ones, or ones of other views, still take).
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CONFIG = Path(os.environ.get("ECONSG_BENCH_QUERY_CONFIG", "configs/demo.yaml"))
TEXTS = ("sofa", "a soft couch", "lamp", "the floor", "a wooden table")
COLD_RUNS = 3


def skip_reason(config: Path = CONFIG) -> str | None:
    """Why the query benchmark cannot run on `config` (None when it can)."""
    from bench import missing_scene

    return missing_scene(config, ("ingest", "features", "splat_rgb", "autoencoder", "splat_semantic", "render"))


def warm_seconds(config: Path = CONFIG, texts=TEXTS) -> list[float]:
    """Seconds of each query of `texts`, in this process, after one load of scene and encoder."""
    from apps.query import Querier, load_scene, slug

    scene = load_scene(config, [])
    querier = Querier(scene, scene.ingest.np("test").tolist(), scene.scorer())
    with tempfile.TemporaryDirectory() as tmp:
        return [querier.answer(t, Path(tmp) / slug(t))[1] for t in texts]


def cold_seconds(config: Path = CONFIG, text: str = "sofa", runs: int = COLD_RUNS, torch_path: bool = False) -> list[float]:
    """Wall seconds of `runs` fresh `econsg query CONFIG TEXT` processes (PNGs to a temporary folder)."""
    script = Path(sys.executable).with_name("econsg")
    cmd = [str(script)] if script.is_file() else [sys.executable, "-m", "pipeline.cli"]
    env = {**os.environ, "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE"),
           "ECONSG_QUERY_TORCH": "1" if torch_path else "0"}
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(runs):
            t0 = time.perf_counter()
            res = subprocess.run(cmd + ["query", str(config), text, "--out", tmp], capture_output=True, text=True, env=env)
            out.append(time.perf_counter() - t0)
            if res.returncode != 0:
                raise RuntimeError(f"{' '.join(cmd)} query {config} {text} failed ({res.returncode}): {res.stderr[-2000:]}")
    return out


def run() -> list[tuple[str, float, str]]:
    why = skip_reason()
    if why:
        print(f"  bench.query: skipped: {why}", file=sys.stderr)
        return []
    warm = warm_seconds()
    cold = cold_seconds()
    cold_torch = cold_seconds(torch_path=True)
    print(f"  bench.query: warm {', '.join(f'{s:.3f}' for s in warm)} s; cold {', '.join(f'{s:.2f}' for s in cold)} s; "
          f"cold through torch {', '.join(f'{s:.2f}' for s in cold_torch)} s", file=sys.stderr)
    return [("query_warm_s", statistics.median(warm), "s"), ("query_cold_s", statistics.median(cold), "s"),
            ("query_cold_torch_s", statistics.median(cold_torch), "s")]


if __name__ == "__main__":
    for name, value, unit in run():
        print(f"{name:34s} {value:10.3f} {unit}")

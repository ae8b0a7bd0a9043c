"""The Dask executor and the s3:// cache (pipeline/executors.py, pipeline/objstore.py).

- `dask_speedup_2_workers`: four small scenes of the two-branch toy stage package
  (tests/pipeline/dask_toy.py; CPU work, not sleeps: 0.6 s per branch, 0.3 s per join, per scene)
  on a LocalCluster of two single-threaded worker processes against one, in this run: wall time of
  one worker / wall time of two (each from an empty cache; cluster start not counted). Target >= 1.7.
- `dask_noop_overhead_s`: a cached (no-op) `econsg run a.yaml b.yaml c.yaml d.yaml --executor dask`
  minus the same with the local executor, wall seconds of fresh processes (median of 3). Nothing is
  stale, so no cluster is started. Target < 3 s.
- `dask_noop_overhead_scheduler_s`: the same with `--scheduler tcp://...` of a running cluster
  (the client connects, nothing is submitted).
- `s3_noop_demo_s`: a cached `econsg run configs/demo.yaml` against the s3:// cache on an
  in-process moto server (median of 3 fresh processes). Needs the demo computed in the folder
  cache first (`make scene`): its artifacts are copied into the bucket (not timed). Target < 3 s.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BRANCH_CPU_S, JOIN_CPU_S, SCENES = 0.6, 0.3, 4


def _toy(tmp: Path) -> tuple[str, Path, list[Path]]:
    sys.path.insert(0, str(ROOT / "tests" / "pipeline"))
    from dask_toy import make_package

    pkg = make_package(tmp / "pkgs")
    cfgs = []
    for i in range(SCENES):
        p = tmp / f"scene{i}.yaml"
        p.write_text(f"name: scene{i}\nscene:\n  n: 4\n  offset: {i}\nleft:\n  cpu_s: {BRANCH_CPU_S}\n"
                     f"right:\n  cpu_s: {BRANCH_CPU_S}\njoin:\n  cpu_s: {JOIN_CPU_S}\n")
        cfgs.append(p)
    return pkg, tmp / "pkgs", cfgs


def _speedup(tmp: Path, pkg: str, pkg_root: Path, cfgs: list[Path]) -> float:
    import dask
    from distributed import LocalCluster

    from pipeline.executors import DaskExecutor, Job, worker_config
    from pipeline.progress import ProgressUI
    from pipeline.runner import Session

    dask.config.set(worker_config())  # as DaskExecutor's own clusters
    os.environ["ECONSG_STAGES"] = pkg
    os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(pkg_root)])
    walls = {}
    for n in (1, 2):
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None) as c:
            ex = DaskExecutor(scheduler=c.scheduler_address)
            try:
                jobs = [Job(Session(cfg, cache=tmp / f"cache{n}", outputs=tmp / f"out{n}")) for cfg in cfgs]
                t0 = time.perf_counter()
                res = ex.run(jobs, ProgressUI(enabled=False))
                walls[n] = time.perf_counter() - t0
            finally:
                ex.close()
        assert len(res.ran) == 4 * SCENES, res.table()
        print(f"  {SCENES} toy scenes on {n} single-threaded worker(s): {walls[n]:.2f} s", file=sys.stderr)
    return walls[1] / walls[2]


def _cli(args: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", *args, "-q"], env=env, cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"econsg run {' '.join(args)} failed: {p.stderr.strip()[-500:]}")
    return wall


def _noop_overhead(tmp: Path, pkg: str, pkg_root: Path, cfgs: list[Path]) -> tuple[float, float]:
    from distributed import LocalCluster

    env = {**os.environ, "ECONSG_STAGES": pkg, "ECONSG_CACHE": str(tmp / "noop-cache"),
           "ECONSG_OUTPUTS": str(tmp / "noop-out"), "PYTHONPATH": os.pathsep.join([str(ROOT), str(pkg_root)])}
    names = [str(c) for c in cfgs]
    _cli(names, env)  # compute once
    local = statistics.median(_cli(names, env) for _ in range(3))
    dask = statistics.median(_cli(names + ["--executor", "dask"], env) for _ in range(3))
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp",
                      dashboard_address=None) as c:
        sched = statistics.median(_cli(names + ["--scheduler", c.scheduler_address], env) for _ in range(3))
    print(f"  no-op of {SCENES} scenes: local {local:.2f} s, dask {dask:.2f} s, dask --scheduler {sched:.2f} s",
          file=sys.stderr)
    return dask - local, sched - local


def _s3_noop_demo(tmp: Path) -> float | None:
    config = ROOT / "configs" / "demo.yaml"
    from pipeline.runner import RunError, Session

    try:
        local = Session(config)
    except RunError as exc:
        print(f"  s3_noop_demo_s skipped: {exc}", file=sys.stderr)
        return None
    stale = [st.name for st in local.status() if st.state != "fresh"]
    if stale:
        print(f"  s3_noop_demo_s skipped: the demo is not computed in {local.cache} "
              f"(stale or missing: {', '.join(stale)}); run `make scene` first", file=sys.stderr)
        return None
    import boto3
    from moto.server import ThreadedMotoServer

    from pipeline.objstore import ObjectCacheStore, push_artifact

    import logging

    logging.getLogger("werkzeug").setLevel(logging.WARNING)
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    try:
        host, port = server.get_host_and_port()
        aws = {"AWS_ENDPOINT_URL": f"http://{host}:{port}", "AWS_ACCESS_KEY_ID": "bench",
               "AWS_SECRET_ACCESS_KEY": uuid.uuid4().hex, "AWS_DEFAULT_REGION": "us-east-1"}
        saved = {k: os.environ.get(k) for k in aws}
        os.environ.update(aws)
        try:
            boto3.client("s3", endpoint_url=aws["AWS_ENDPOINT_URL"]).create_bucket(Bucket="econsg-bench")
            url = "s3://econsg-bench/cache"
            remote = ObjectCacheStore(url, local.scene)
            for name, p in local.plan.items():
                push_artifact(local.store, remote, name, p.key)
            env = {**os.environ, "ECONSG_CACHE": url, "ECONSG_OUTPUTS": str(tmp / "s3-out")}
            _cli([str(config)], env)  # publishes outputs/ once
            wall = statistics.median(_cli([str(config)], env) for _ in range(3))
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    finally:
        server.stop()
    print(f"  no-op demo run on the s3:// cache (moto): {wall:.2f} s", file=sys.stderr)
    return wall


def run() -> list[tuple[str, float, str]]:
    rows = []
    saved = {k: os.environ.get(k) for k in ("ECONSG_STAGES", "PYTHONPATH")}
    try:
        with tempfile.TemporaryDirectory() as d:
            tmp = Path(d)
            pkg, pkg_root, cfgs = _toy(tmp)
            rows.append(("dask_speedup_2_workers", _speedup(tmp, pkg, pkg_root, cfgs), "x"))
            over, sched = _noop_overhead(tmp, pkg, pkg_root, cfgs)
            rows += [("dask_noop_overhead_s", over, "s"), ("dask_noop_overhead_scheduler_s", sched, "s")]
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    with tempfile.TemporaryDirectory() as d:
        wall = _s3_noop_demo(Path(d))
    if wall is not None:
        rows.append(("s3_noop_demo_s", wall, "s"))
    return rows

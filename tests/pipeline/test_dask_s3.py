"""The Dask executor and the s3:// cache, on real parts: moto's threaded S3 server in this process
and real Dask LocalClusters (threads, and for worker deaths, processes)."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")
pytest.importorskip("obstore")
pytest.importorskip("moto")

import dask
from typer.testing import CliRunner

from pipeline.executors import DaskExecutor, ExecutorError, Job, LocalExecutor, worker_config
from pipeline.progress import ProgressUI
from pipeline.runner import Session

from dask_toy import make_package

ROOT = Path(__file__).resolve().parents[2]
# the clusters these tests start themselves get what DaskExecutor gives its own (no profiler where
# CPython 3.11 < 3.11.9 can deadlock on it)
dask.config.set(worker_config())
SECRET = "s3cr3t-" + uuid.uuid4().hex
KEY_ID = "AKID" + uuid.uuid4().hex[:12].upper()


@pytest.fixture(scope="module")
def moto_server():
    import logging

    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.WARNING)  # a line per request otherwise
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    yield f"http://{host}:{port}"
    server.stop()


def _aws_env(endpoint: str) -> dict:
    return {"AWS_ENDPOINT_URL": endpoint, "AWS_ACCESS_KEY_ID": KEY_ID, "AWS_SECRET_ACCESS_KEY": SECRET,
            "AWS_DEFAULT_REGION": "us-east-1"}


def _make_bucket(endpoint: str) -> str:
    import boto3

    name = "econsg-" + uuid.uuid4().hex[:10]
    boto3.client("s3", endpoint_url=endpoint, aws_access_key_id=KEY_ID, aws_secret_access_key=SECRET,
                 region_name="us-east-1").create_bucket(Bucket=name)
    return name


@pytest.fixture(scope="module")
def pkg_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("dtoy")
    return root, make_package(root)


@pytest.fixture(scope="module")
def cluster():
    """Two single-threaded in-process workers."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as c:
        yield c


@pytest.fixture
def env(tmp_path, monkeypatch, moto_server, pkg_root):
    root, pkg = pkg_root
    for k, v in _aws_env(moto_server).items():
        monkeypatch.setenv(k, v)
    bucket = _make_bucket(moto_server)
    counts = tmp_path / "counts"
    counts.mkdir()
    monkeypatch.setenv("ECONSG_STAGES", pkg)
    monkeypatch.setenv("DTOY_COUNT_DIR", str(counts))
    monkeypatch.setenv("ECONSG_OUTPUTS", str(tmp_path / "outputs"))
    url = f"s3://{bucket}/runs"
    monkeypatch.setenv("ECONSG_CACHE", url)
    cfgs = []
    for name, offset in (("sa", 0.0), ("sb", 10.0)):
        p = tmp_path / f"{name}.yaml"
        p.write_text(f"name: {name}\nscene:\n  n: 4\n  offset: {offset}\nleft:\n  sleep_s: 0.4\nright:\n  sleep_s: 0.4\n")
        cfgs.append(p)
    return dict(url=url, bucket=bucket, counts=counts, cfgs=cfgs, tmp=tmp_path, pkg=pkg, pkg_root=root,
                endpoint=moto_server)


def computations(counts: Path, stage: str | None = None) -> list[dict]:
    out = [json.loads(p.read_text()) for p in counts.glob("*-*.json")]
    return [o for o in out if stage is None or o["stage"] == stage]


def quiet() -> ProgressUI:
    return ProgressUI(enabled=False)


def test_two_scenes_on_dask_into_s3_equal_a_local_run_and_rerun_is_a_no_op(env, cluster, tmp_path, monkeypatch):
    monkeypatch.setenv("DTOY_COUNT_DIR", str(tmp_path))  # the local run's computations are not counted
    local = [Session(c, cache=tmp_path / "local-cache", outputs=tmp_path / "local-out") for c in env["cfgs"]]
    LocalExecutor().run([Job(s) for s in local], quiet())
    monkeypatch.setenv("DTOY_COUNT_DIR", str(env["counts"]))
    # the independent branches of one scene run at the same time. Checked on one worker with two
    # threads: where Dask places a task (data locality pulls both branches to the worker that ran
    # ingest, and stealing may not move one within the sleep) is Dask's business, not ours
    from distributed import LocalCluster

    wide = env["tmp"] / "wide.yaml"  # branches long enough to see them overlap on a busy machine
    wide.write_text("name: wide\nleft:\n  sleep_s: 1.5\nright:\n  sleep_s: 1.5\n")
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as two:
        one = DaskExecutor(scheduler=two.scheduler_address).run([Job(Session(wide))], quiet())
    assert [r.action for r in one.rows] == ["ran"] * 4, one.table()
    left, right = computations(env["counts"], "left"), computations(env["counts"], "right")
    assert left[0]["start"] < right[0]["end"] and right[0]["start"] < left[0]["end"]
    ex = DaskExecutor(scheduler=cluster.scheduler_address)
    try:
        both = ex.run([Job(Session(c)) for c in env["cfgs"]], quiet())
        assert [r.action for r in both.rows] == ["ran"] * 8, both.table()
        assert {r.worker for r in both.rows if r.action == "ran"} <= {w for w in cluster.scheduler_info["workers"]}
        # same keys, same arrays, read back from the bucket
        for c, ls in zip(env["cfgs"], local):
            s = Session(c)
            assert {n: p.key for n, p in s.plan.items()} == {n: p.key for n, p in ls.plan.items()}
            assert [st.state for st in s.status()] == ["fresh"] * 4
            for stage, arrays in (("ingest", ["values"]), ("left", ["frames"]), ("right", ["plus"]),
                                  ("join", ["total"])):
                a, b = s.open_latest(stage), ls.open_latest(stage)
                for name in arrays:
                    np.testing.assert_array_equal(a.np(name), b.np(name))
            # published files came back to the client through the cache
            out = env["tmp"] / "outputs" / s.scene / "metrics.json"
            assert json.loads(out.read_text()) == {"total": s.open_latest("join").attrs["total"]}
        n_before = len(computations(env["counts"]))
        again = ex.run([Job(Session(c)) for c in env["cfgs"]], quiet())
        assert [r.action for r in again.rows] == ["cached"] * 8
        assert len(computations(env["counts"])) == n_before == 12
    finally:
        ex.close()
    # credentials appear in no artifact attribute
    s = Session(env["cfgs"][0])
    for stage in s.graph.names:
        text = json.dumps(s.store.read_attrs(stage, s.plan[stage].key))
        assert SECRET not in text and KEY_ID not in text


def test_two_clients_racing_compute_each_key_once(env, cluster):
    results, errors = [], []
    barrier = threading.Barrier(2)

    def one():
        ex = DaskExecutor(scheduler=cluster.scheduler_address)
        try:
            jobs = [Job(Session(env["cfgs"][0]))]
            barrier.wait()
            results.append(ex.run(jobs, quiet()))
        except BaseException as exc:  # reported below
            errors.append(exc)
        finally:
            ex.close()

    threads = [threading.Thread(target=one) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors, errors
    for stage in ("ingest", "left", "right", "join"):
        assert len(computations(env["counts"], stage)) == 1, stage
    for r in results:
        assert all(row.action in ("ran", "cached") for row in r.rows), r.table()


def test_stage_error_is_printed_as_locally_and_other_scenes_finish(env, cluster):
    from pipeline.cli import app

    bad = env["tmp"] / "bad.yaml"
    bad.write_text("name: bad\nscene:\n  n: 3\njoin:\n  fail: true\n")
    r = CliRunner().invoke(app, ["run", str(bad), str(env["cfgs"][0]), "--scheduler", cluster.scheduler_address])
    assert r.exit_code == 1, r.output
    assert "stage join failed: join.fail: asked to fail" in r.output
    assert "scene bad" in r.output
    lines = [l.split() for l in r.stdout.splitlines()[2:]]
    assert ["bad", "join", "failed"] == lines[3][:3]
    assert [l[2] for l in lines[4:]] == ["ran"] * 4  # the other scene finished
    assert SECRET not in r.output and KEY_ID not in r.output
    # status and show work on s3:// as on a folder
    r = CliRunner().invoke(app, ["status", str(env["cfgs"][0])])
    assert r.exit_code == 0 and r.stdout.count("fresh") == 4, r.output
    r = CliRunner().invoke(app, ["show", str(env["cfgs"][0]), "join"])
    assert r.exit_code == 0, r.output
    assert f"{env['url']}/sa/join/" in r.stdout and "total: shape (1,)" in r.stdout


def test_suite_file_runs_rows_with_their_variants(env, cluster):
    from pipeline.cli import app

    suite = env["tmp"] / "suite.yaml"
    suite.write_text(f"configs: [{env['cfgs'][0]}]\nrows:\n  - name: full\n  - name: more\n    set: [scene.n=6]\n")
    r = CliRunner().invoke(app, ["run", "--suite", str(suite), "--scheduler", cluster.scheduler_address, "-q"])
    assert r.exit_code == 0, r.output
    lines = [l.split() for l in r.stdout.splitlines()[2:]]
    assert [l[1] for l in lines] == ["full"] * 4 + ["more"] * 4
    s = Session(env["cfgs"][0], ["scene.n=6"])
    assert s.store.latest("join", "suite-more") == s.plan["join"].key
    assert Session(env["cfgs"][0]).store.latest("join") != s.plan["join"].key


def test_resources_are_asked_for_and_a_missing_one_is_a_clear_error(env, cluster, monkeypatch):
    from pipeline import executors

    monkeypatch.setattr(executors, "GPU_STAGES", {"join": {"GPU": 1}})
    ex = DaskExecutor(scheduler=cluster.scheduler_address)
    try:
        with pytest.raises(ExecutorError, match=r"stage join of scene sa needs resource GPU=1, but no worker of \S+ offers it"):
            ex.run([Job(Session(env["cfgs"][0]))], quiet(), device="cuda")
        assert computations(env["counts"]) == []  # nothing ran
    finally:
        ex.close()
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None,
                      resources={"GPU": 1}) as gpu:
        ex = DaskExecutor(scheduler=gpu.scheduler_address)
        try:
            res = ex.run([Job(Session(env["cfgs"][0]))], quiet(), device="cuda")
        finally:
            ex.close()
    assert [r.action for r in res.rows] == ["ran"] * 4


def test_unreachable_scheduler_and_bucket_fail_before_any_stage(env, tmp_path, monkeypatch):
    from pipeline.cli import app

    cfg = str(env["cfgs"][0])
    r = CliRunner().invoke(app, ["run", cfg, "--scheduler", "tcp://127.0.0.1:9", "-q"])
    assert r.exit_code == 1 and "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in r.output, r.output
    monkeypatch.setenv("ECONSG_CACHE", "s3://no-such-bucket-econsg/x")
    r = CliRunner().invoke(app, ["run", cfg, "-q"])
    assert r.exit_code == 2 and "cache s3://no-such-bucket-econsg/x: the bucket does not exist" in r.output, r.output
    monkeypatch.setenv("ECONSG_CACHE", env["url"])
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")
    r = CliRunner().invoke(app, ["status", cfg])
    assert r.exit_code == 2 and f"cache {env['url']}: the endpoint cannot be reached" in r.output, r.output
    monkeypatch.setenv("AWS_ENDPOINT_URL", env["endpoint"])
    import moto.settings

    monkeypatch.setattr(moto.settings, "INITIAL_NO_AUTH_ACTION_COUNT", 0)  # moto checks keys from now on
    r = CliRunner().invoke(app, ["run", cfg, "-q"])
    assert r.exit_code == 2 and f"cache {env['url']}: access refused" in r.output, r.output
    for out in (r.output,):
        assert SECRET not in out and KEY_ID not in out
    assert computations(env["counts"]) == []


KILL_AT_COMMIT = r"""
import os, signal, sys
import pipeline.objstore as o
orig = o.ObjectCacheStore._commit
def commit(self, stage, key, marker, replace):
    if stage == "join":
        os.kill(os.getpid(), signal.SIGKILL)  # data uploaded, marker not yet
    return orig(self, stage, key, marker, replace)
o.ObjectCacheStore._commit = commit
from pipeline.cli import app
sys.argv = ["econsg", "run", sys.argv[1], "-q"]
app()
"""


def test_upload_interrupted_between_data_and_marker_is_invisible_and_recomputed(env):
    from pipeline.cli import app

    cfg = str(env["cfgs"][0])
    child_env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(env["pkg_root"])])}
    p = subprocess.run([sys.executable, "-c", KILL_AT_COMMIT, cfg], env=child_env, cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == -signal.SIGKILL, p.stderr
    s = Session(cfg)
    states = {st.name: st.state for st in s.status()}
    assert states == {"ingest": "fresh", "left": "fresh", "right": "fresh", "join": "missing"}
    uploads = s.store.uploads("join", s.plan["join"].key)
    assert len(uploads) == 1 and next(iter(uploads.values()))[0] > 0  # the data is there, unseen
    r = CliRunner().invoke(app, ["run", cfg, "-q"])
    assert r.exit_code == 0, r.output
    assert [l.split()[1] for l in r.stdout.splitlines()[2:]] == ["cached"] * 3 + ["ran"]
    assert len(computations(env["counts"], "join")) == 2
    s = Session(cfg)
    assert s.open_latest("join").attrs["total"] == pytest.approx(82.0)
    r = CliRunner().invoke(app, ["gc", "--upload-grace", "0"])
    assert r.exit_code == 0 and "uncommitted upload" in r.stdout and "in 1 artifacts" in r.stdout, r.output
    assert len(s.store.uploads("join", s.plan["join"].key)) == 1
    assert Session(cfg).open_latest("join").attrs["total"] == pytest.approx(82.0)


def test_two_writers_of_one_key_one_wins_the_other_reuses(env):
    """The create-only marker, without Dask: two sessions publish the same key."""
    from pipeline.objstore import ObjectCacheStore
    from pipeline.stage import Outputs

    a, b = ObjectCacheStore(env["url"], "w"), ObjectCacheStore(env["url"], "w")
    oa, ob = Outputs(), Outputs()
    oa.add("x", np.arange(3), ("i",))
    ob.add("x", np.arange(3) + 100, ("i",))
    a.write("st", "k1", oa, {"who": "a"})
    b.write("st", "k1", ob, {"who": "b"})  # loses: its upload is removed, a's stays
    fresh = ObjectCacheStore(env["url"], "w")
    assert fresh.read_attrs("st", "k1")["who"] == "a"
    np.testing.assert_array_equal(fresh.open("st", "k1").np("x"), np.arange(3))
    assert len(fresh.uploads("st", "k1")) == 1


@pytest.fixture
def process_cluster(env):
    """Two single-threaded worker processes (they inherit this environment), one death allowed."""
    import dask
    from distributed import LocalCluster

    os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(env["pkg_root"])])
    try:
        with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
            with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
                yield c
    finally:
        os.environ.pop("PYTHONPATH", None)


@pytest.mark.slow
def test_worker_killed_mid_stage_is_retried_and_a_worker_that_always_dies_fails_its_stage(env, process_cluster):
    pid_file = env["counts"] / "right.pid"
    killed = []

    def killer():
        deadline = time.time() + 60
        while time.time() < deadline and not pid_file.exists():
            time.sleep(0.05)
        time.sleep(0.1)
        pid = int(pid_file.read_text())
        pid_file.unlink()
        os.kill(pid, signal.SIGKILL)
        killed.append(pid)

    cfg = env["tmp"] / "slow.yaml"
    cfg.write_text("name: slow\nscene:\n  n: 4\nright:\n  sleep_s: 3\n")
    dies = env["tmp"] / "dies.yaml"
    dies.write_text("name: dies\nscene:\n  n: 2\nright:\n  die: true\n")
    t = threading.Thread(target=killer)
    t.start()
    ex = DaskExecutor(scheduler=process_cluster.scheduler_address)
    try:
        res = ex.run([Job(Session(cfg))], quiet())
    finally:
        t.join()
    assert killed
    assert [r.action for r in res.rows] == ["ran"] * 4, res.table()
    s = Session(cfg)
    assert [st.state for st in s.status()] == ["fresh"] * 4
    np.testing.assert_array_equal(s.open_latest("right").np("plus"), np.arange(4) + 1)
    assert len(s.store.uploads("right", s.plan["right"].key)) == 1  # the killed attempt left nothing
    assert s.open_latest("join").attrs["total"] == pytest.approx(82.0)
    # a stage whose worker dies every time: failed, named, and the other scene finishes
    other = env["tmp"] / "other.yaml"
    other.write_text("name: other\nscene:\n  n: 3\n")
    try:
        res = ex.run([Job(Session(dies)), Job(Session(other))], quiet())
    finally:
        ex.close()
    rows = {(r.scene, r.stage): r for r in res.rows}
    assert rows[("dies", "right")].action == "failed"
    assert "stage right failed: its worker died" in rows[("dies", "right")].error
    assert "scene dies" in rows[("dies", "right")].error
    assert rows[("dies", "join")].action == "skipped"
    assert [rows[("other", n)].action for n in ("ingest", "left", "right", "join")] == ["ran"] * 4


def test_damaged_artifact_in_the_bucket_is_detected_set_aside_and_recomputed(env):
    """The integrity manifest works over the object store too (pipeline/integrity.py via zarr)."""
    import obstore

    from pipeline.cli import app

    cfg = str(env["cfgs"][0])
    assert CliRunner().invoke(app, ["run", cfg, "-q"]).exit_code == 0
    s = Session(cfg)
    key = s.plan["right"].key
    upload = s.store._upload_of("right", key)
    chunk = f"sa/right/{key}.zarr/{upload}/plus/c/0"
    obstore.put(s.store.base, chunk, b"garbage")  # another size than the manifest says
    r = CliRunner().invoke(app, ["verify", cfg, "--report-only"])
    assert r.exit_code == 1 and "damaged  sa/right" in r.stdout, r.output
    r = CliRunner().invoke(app, ["run", cfg, "-q"])
    assert r.exit_code == 0, r.output
    assert [l.split()[1] for l in r.stdout.splitlines()[2:]] == ["cached", "cached", "ran", "cached"]
    s = Session(cfg)
    assert s.store._upload_of("right", key) != upload
    np.testing.assert_array_equal(s.open_latest("right").np("plus"), np.arange(4) + 1)


def test_workers_we_start_have_no_profiler_where_the_interpreter_can_deadlock_on_it(monkeypatch):
    from pipeline import executors

    for version, off in (((3, 11, 7, "final", 0), True), ((3, 11, 9, "final", 0), False), ((3, 12, 1, "final", 0), False)):
        monkeypatch.setattr(sys, "version_info", version)
        assert (executors.worker_config() == {"distributed.worker.profile.enabled": False}) is off
    monkeypatch.undo()
    ex = DaskExecutor(workers=1, threads_per_worker=1, processes=False)
    try:
        with dask.config.set({"distributed.worker.profile.enabled": True}):  # what a user's config may say
            ex.connect()
        (worker,) = ex._cluster.workers.values()
        assert ("profile" in worker.periodic_callbacks) is (not executors.worker_config())
    finally:
        ex.close()

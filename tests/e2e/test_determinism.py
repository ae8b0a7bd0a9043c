"""Bit-for-bit reproducibility (issue 15): the whole graph run twice, into two empty caches, with
the same config, seed and library versions — once a stage at a time on two torch threads, once
with two stages side by side (`jobs=2`) on one — gives the same bytes in every array of every
stage's artifact: the rasteriser sums in a fixed order and the autoencoder trains on its own
thread count, so no array depends on how many threads the machine has. Small sizes so the two runs take well under a minute and a half."""

import json
import re

import numpy as np
import pytest

from pipeline.runner import Session
from pipeline.store import Store

SMALL = """
name: twice
scene: {format: synthetic, synthetic: {width: 128, height: 96, num_views: 20}, test_every: 5}
depth: {source: dataset}
splat_rgb: {train: {iterations: 60, max_gaussians: 6000}, init_depth_points: 5000}
splat_semantic: {iterations: 40}
autoencoder: {epochs: 5, min_steps: 0}
"""


def _run(root, cfg, name, jobs=1, threads=None):
    import torch

    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        session = Session(cfg, cache=root / f"cache-{name}", outputs=root / f"outputs-{name}")
        result = session.run(jobs=jobs)
    finally:
        torch.set_num_threads(before)
    return session, result


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("twice")
    cfg = root / "twice.yaml"
    cfg.write_text(SMALL)
    a, ra = _run(root, cfg, "a", threads=2)
    # stages side by side, on one torch thread: the same bytes as one at a time on two
    b, rb = _run(root, cfg, "b", jobs=2, threads=1)
    return a, b, ra


def _without_timings(name: str, a: np.ndarray) -> np.ndarray:
    """The two published files that embed wall-clock measurements, minus those: metrics.json's
    `timings_s` (each stage's duration), report.html's stage-timings table and its render-time row.
    Everything else in them is compared byte for byte."""
    if name == "published__metrics.json":
        metrics = json.loads(bytes(a))
        metrics.pop("timings_s")
        return np.frombuffer(json.dumps(metrics, sort_keys=True).encode(), np.uint8)
    if name == "published__report.html":
        html = bytes(a).decode()
        start = html.index("<h2>Stage timings</h2>")
        end = min(i for i in (html.find("<h2>", start + 1), html.find('<p id="image-check"', start), len(html)) if i >= 0)
        html = re.sub(r"<tr><td>render time per test view</td><td>[^<]*</td></tr>", "", html[:start] + html[end:])
        return np.frombuffer(html.encode(), np.uint8)
    return a


def _bits(a: np.ndarray) -> bytes:
    if a.dtype.hasobject:  # string arrays
        return repr(a.tolist()).encode()
    return np.ascontiguousarray(a).view(np.uint8).tobytes()


def test_every_stage_ran_in_both_caches(two_runs):
    a, b, ra = two_runs
    assert ra.ran == a.graph.names
    assert [s for s, _, _ in Store(a.cache, "twice").artifacts()] == [s for s, _, _ in Store(b.cache, "twice").artifacts()]


def test_every_array_of_every_stage_is_bit_identical(two_runs):
    a, b, _ = two_runs
    sa, sb = Store(a.cache, "twice"), Store(b.cache, "twice")
    compared, differ = 0, []
    for name in a.graph.names:
        key = a.plan[name].key
        assert key == b.plan[name].key
        va, vb = sa.open(name, key), sb.open(name, key)
        assert sorted(va.names()) == sorted(vb.names()), name
        for arr in va.names():
            x, y = (_without_timings(arr, np.asarray(v[arr][...])) for v in (va, vb))
            compared += 1
            if x.dtype != y.dtype or x.shape != y.shape or _bits(x) != _bits(y):
                same_shape = x.shape == y.shape and not x.dtype.hasobject
                detail = f"max |diff| {np.abs(x.astype(np.float64) - y.astype(np.float64)).max()}" \
                    if same_shape and x.size else f"{x.dtype}{x.shape} vs {y.dtype}{y.shape}"
                differ.append(f"{name}.{arr}: {detail}")
    assert not differ, "arrays that differ between the two runs: " + "; ".join(differ)
    assert compared > 40


def test_cpu_artifacts_say_they_are_reproducible(two_runs):
    a, _, _ = two_runs
    store = Store(a.cache, "twice")
    for name in ("sfm", "splat_rgb", "splat_semantic"):
        assert store.read_attrs(name, a.plan[name].key).get("reproducible") is True, name

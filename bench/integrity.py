"""Cost of the checksum manifests (pipeline/integrity.py) on an artifact shaped like the demo's
largest ones: 48 frames of float16 features (30x40x384, ~42 MiB, one chunk a frame) and an array
of 1000 small chunks (like `prompt`'s boxes and masks), written through the store.

- `manifest_write_share`: seconds of writing the manifest (reading back and CRC-ing every file)
  over the seconds of the whole `Store.write`, manifest included: the worst case, an artifact that
  is all writing. (The target, < 5 %, is of a cold demo run, where writes are a small part of each
  stage: there the manifests of all 16 artifacts took 0.6-1.0 s of a 622 s run.)
- `manifest_cheap_check_ms`: the check `status` and the runner make (every file there with its
  size, every metadata document parses).
- `manifest_deep_check_s`: the check `econsg verify` makes (every CRC).
"""

from __future__ import annotations

import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

REPEATS = 3


def run() -> list[tuple[str, float, str]]:
    from pipeline import integrity
    from pipeline.stage import Outputs
    from pipeline.store import Store

    rng = np.random.default_rng(0)
    out = Outputs()
    out.add("features", rng.normal(size=(48, 30, 40, 384)).astype(np.float16), ("view", "y", "x", "feature"))
    out.add("boxes", rng.integers(0, 160, size=(1000, 4)).astype(np.int32), ("region", "corner"))
    shares, cheap, deep = [], [], []
    real = integrity.write_manifest
    for _ in range(REPEATS):
        root = Path(tempfile.mkdtemp(prefix="bench-integrity-"))
        spent = []

        def timed(target):
            t = time.perf_counter()
            m = real(target)
            spent.append(time.perf_counter() - t)
            return m

        integrity.write_manifest = timed
        try:
            store = Store(root, "bench", ("view", "region"))
            t0 = time.perf_counter()
            path = store.write("features", "k", out, attrs={})
            total = time.perf_counter() - t0
        finally:
            integrity.write_manifest = real
        shares.append(spent[0] / total)
        t = time.perf_counter()
        assert not integrity.check(path)
        cheap.append((time.perf_counter() - t) * 1000)
        t = time.perf_counter()
        assert not integrity.check(path, deep=True)
        deep.append(time.perf_counter() - t)
        shutil.rmtree(root)
    return [("manifest_write_share", statistics.median(shares), "ratio"),
            ("manifest_cheap_check_ms", statistics.median(cheap), "ms"),
            ("manifest_deep_check_s", statistics.median(deep), "s")]

"""`make bench`: run every benchmark module, print one table, write outputs/bench.json (flat)."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pkgutil
import platform
import sys
import time
import traceback
from pathlib import Path

import bench


def machine() -> str:
    try:
        import psutil

        mem = f"{psutil.virtual_memory().total / 2 ** 30:.0f} GiB"
    except ImportError:
        mem = "?"
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, {mem}, Python {platform.python_version()}"


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    ap.add_argument("only", nargs="*", help="benchmark modules to run (default: all)")
    ap.add_argument("--out", default=os.environ.get("ECONSG_OUTPUTS", "outputs") + "/bench.json")
    args = ap.parse_args()
    names = sorted(m.name for m in pkgutil.iter_modules(bench.__path__) if not m.name.startswith("_"))
    if args.only:
        unknown = sorted(set(args.only) - set(names))
        if unknown:
            print(f"unknown benchmark(s) {unknown}; have {names}", file=sys.stderr)
            return 2
        names = args.only
    rows, failed = [], []
    for name in names:
        t0 = time.perf_counter()
        print(f"running bench.{name} ...", file=sys.stderr, flush=True)
        try:
            got = importlib.import_module(f"bench.{name}").run()
        except Exception:  # a broken benchmark is reported, the others still run
            traceback.print_exc()
            failed.append(name)
            continue
        rows += [(name, n, float(v), u) for n, v, u in got]
        print(f"  bench.{name}: {len(got)} figures in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    width = max([len(r[1]) for r in rows] + [6])
    print(f"\nmachine: {machine()}\n")
    print(f"{'figure':<{width}}  {'value':>12}  unit   module")
    print(f"{'-' * width}  {'-' * 12}  -----  ------")
    for mod, n, v, u in rows:
        print(f"{n:<{width}}  {v:>12.4g}  {u:<5}  {mod}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {n: v for _, n, v, _ in rows}
    previous = json.loads(out.read_text()) if out.exists() and args.only else {}
    out.write_text(json.dumps({**previous, **payload}, indent=2, sort_keys=True) + "\n")
    print(f"\nwrote {out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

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


def merge(previous: dict, owner: dict, rows: list, ran: set) -> tuple[dict, dict]:
    """bench.json after a run of some modules: the other modules' figures of earlier runs stay; a
    module that ran now replaces all of its own, so a figure it no longer gives (another seed
    list's, another config's) goes. `owner` ({figure: module}, the sidecar bench.modules.json)
    tells them apart; a figure of unknown module stays unless this run gives it."""
    kept = {n: v for n, v in previous.items() if owner.get(n) not in ran}
    figures = {**kept, **{n: v for _, n, v, _ in rows}}
    owners = {n: m for n, m in owner.items() if n in kept} | {n: mod for mod, n, _, _ in rows}
    return figures, owners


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
    side = out.with_name(out.stem + ".modules.json")
    previous = json.loads(out.read_text()) if out.exists() and args.only else {}
    owner = json.loads(side.read_text()) if side.exists() and args.only else {}
    figures, owner = merge(previous, owner, rows, {mod for mod in names if mod not in failed})
    out.write_text(json.dumps(figures, indent=2, sort_keys=True) + "\n")
    side.write_text(json.dumps(owner, indent=2, sort_keys=True) + "\n")
    print(f"\nwrote {out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

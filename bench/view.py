"""`econsg view` on the demo scene (configs/demo.yaml), measured only when its cache holds the
fitted scene (else skipped, with the reason printed); `ECONSG_BENCH_QUERY_CONFIG` names another.

- `view_first_frame_s`: wall seconds from starting a fresh `econsg view CONFIG --port P` process to
  a websocket client (apps/viser_client.py, what a browser tab does) holding the scene's splats.
  Target: < 5 s.
- `view_ready_s`: from the same start to the query box being enabled (text encoder and g loaded in
  the background while the splats are already shown).
- `view_query_ms`: median milliseconds from a query text to its recoloured splats handed to viser,
  over a few texts, in one viewer (`apps.view.Viewer.run_query`; the demo's 40k Gaussians).
  Target: < 100 ms.
"""

from __future__ import annotations

import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

from bench.query import CONFIG, TEXTS, skip_reason


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def first_frame_seconds(config: Path = CONFIG, timeout: float = 120.0) -> tuple[float, float]:
    """(start -> splats at a client, start -> query box enabled) of a fresh `econsg view` process."""
    from apps.viser_client import Client, is_splats

    port = free_port()
    script = Path(sys.executable).with_name("econsg")
    cmd = [str(script)] if script.is_file() else [sys.executable, "-m", "pipeline.cli"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd + ["view", str(config), "--port", str(port)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    client = None
    try:
        while client is None:
            if proc.poll() is not None:
                raise RuntimeError(f"econsg view exited {proc.returncode}: {proc.stderr.read()[-2000:]}")
            if time.perf_counter() - t0 > timeout:
                raise RuntimeError("econsg view did not listen in time")
            try:
                client = Client(port)
            except OSError:
                time.sleep(0.05)
        client.wait_for(is_splats, timeout=timeout)
        first = time.perf_counter() - t0

        def enabled(m):
            return m.get("type") == "GuiUpdateMessage" and m.get("updates", {}).get("disabled") is False
        client.wait_for(enabled, timeout=timeout)
        return first, time.perf_counter() - t0
    finally:
        if client is not None:
            client.close()
        proc.terminate()
        proc.wait(timeout=30)


def query_milliseconds(config: Path = CONFIG, texts=TEXTS) -> list[float]:
    from apps.view import Viewer

    viewer = Viewer(config, [], "127.0.0.1", free_port())
    try:
        viewer.ready.wait(300)
        if viewer.load_error:
            raise RuntimeError(viewer.load_error)
        viewer.run_query("object")  # first-call costs (imports of the colour map) aside
        return [viewer.run_query(t) for t in texts]
    finally:
        viewer.stop()


def run() -> list[tuple[str, float, str]]:
    why = skip_reason()
    if why:
        print(f"  bench.view: skipped: {why}", file=sys.stderr)
        return []
    first, ready = first_frame_seconds()
    ms = query_milliseconds()
    print(f"  bench.view: first frame {first:.2f} s, query box ready {ready:.2f} s; queries "
          f"{', '.join(f'{m:.1f}' for m in ms)} ms", file=sys.stderr)
    return [("view_first_frame_s", first, "s"), ("view_ready_s", ready, "s"), ("view_query_ms", statistics.median(ms), "ms")]


if __name__ == "__main__":
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    for name, value, unit in run():
        print(f"{name:34s} {value:10.3f} {unit}")

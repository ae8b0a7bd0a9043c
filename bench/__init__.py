"""Benchmarks: each module `bench/<topic>.py` has `run() -> list[(name, value, unit)]`."""

from __future__ import annotations

from pathlib import Path


def missing_scene(config: Path, stages: tuple[str, ...], overrides: list[str] | None = None) -> str | None:
    """Why a benchmark that reads these stages' cached artifacts of `config` (with `--set`
    `overrides`) cannot run (None: it can)."""
    if not config.is_file():
        return f"{config} does not exist (run from the repository root)"
    from pipeline.api import RunError, session
    from pipeline.graph import GraphError

    try:
        s = session(config, list(overrides or []))
        for stage in stages:
            s.open_latest(stage)
    except (RunError, GraphError) as exc:
        return f"the demo scene is not computed or is stale in the cache ({exc})"
    return None

"""The runner's Python API, for commands (query, edit, export, ablation) and notebooks."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

from .progress import ProgressUI
from .runner import DEFAULT_JOBS, RunError, RunResult, Session
from .stage import ArtifactView


def session(config_path: str | Path, overrides: Iterable[str] = ()) -> Session:
    return Session(config_path, overrides)


def open_latest(config_path: str | Path, stage: str, overrides: Iterable[str] = ()) -> ArtifactView:
    """The artifact of `stage` for this config; a RunError naming the stage to run if it is missing."""
    return Session(config_path, overrides).open_latest(stage)


def run(config_path: str | Path, overrides: Iterable[str] = (), until: str | None = None,
        variant: str = "", force: Iterable[str] = (), progress: bool = True, jobs: int = DEFAULT_JOBS) -> RunResult:
    """Run the config (with `--set`-style overrides) through `until`, up to `jobs` stages at once;
    pointers go to `latest.<variant>`."""
    s = Session(config_path, overrides)
    return s.run(until=until, force=force, variant=variant, ui=ProgressUI(enabled=progress), jobs=jobs)


__all__ = ["session", "open_latest", "run", "RunError", "RunResult", "Session"]

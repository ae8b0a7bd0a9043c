"""Progress for long work: a rich bar (count, rate, ETA) per stage on a terminal, sparse lines elsewhere."""

from __future__ import annotations

import sys
import threading
import time
from typing import Any, Iterable, Iterator

from rich.console import Console
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TaskProgressColumn, TextColumn,
                           TimeElapsedColumn, TimeRemainingColumn)
from rich.text import Text
from rich.progress import ProgressColumn


class RateColumn(ProgressColumn):
    def render(self, task) -> Text:
        speed = task.finished_speed or task.speed
        if speed is None:
            return Text("", style="progress.data.speed")
        unit = task.fields.get("unit", "it")
        return Text(f"{speed:.1f} {unit}/s" if speed >= 1 else f"{1 / speed:.2f} s/{unit}",
                    style="progress.data.speed")


class Cancelled(KeyboardInterrupt):
    """Raised inside a running stage at its next progress step after the run was interrupted
    (Ctrl-C while stages run on worker threads): the stage writes no artifact."""


class ProgressUI:
    """Owns the live display of one run; `factory` is what stages get through Context.progress."""

    def __init__(self, console: Console | None = None, enabled: bool = True):
        self.console = console or Console(stderr=True)
        self.live = enabled and self.console.is_terminal
        self.enabled = enabled
        self.progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            TaskProgressColumn(), RateColumn(), TimeElapsedColumn(), TextColumn("eta"),
            TimeRemainingColumn(), console=self.console, transient=False, disable=not self.live)
        self.stage = ""
        self._cancelled = threading.Event()

    def cancel(self) -> None:
        """Make every stage iterating a progress bar of this display stop at its next step."""
        self._cancelled.set()

    def resume(self) -> None:
        """Let stages iterate again (a new run on this display)."""
        self._cancelled.clear()

    def _check(self) -> None:
        if self._cancelled.is_set():
            raise Cancelled("the run was interrupted")

    def __enter__(self) -> "ProgressUI":
        if self.live:
            self.progress.start()
        return self

    def __exit__(self, *exc) -> None:
        if self.live:
            self.progress.stop()

    def log(self, msg: str) -> None:
        if self.enabled:
            self.console.print(msg, highlight=False)

    def warn(self, msg: str) -> None:
        """A line shown even with --quiet (damage found, an artifact recomputed)."""
        self.console.print(msg, highlight=False)

    def factory(self, iterable: Iterable, total: int | None = None, desc: str = "", unit: str = "it",
                stage: str | None = None) -> Iterator:
        stage = self.stage if stage is None else stage
        label = f"{stage}: {desc}" if desc else stage
        if self.live:
            task = self.progress.add_task(label, total=total, unit=unit)
            try:
                for item in iterable:
                    self._check()
                    yield item
                    self.progress.advance(task)
            finally:
                self.progress.update(task, completed=self.progress.tasks[task].completed)
            return
        # not a terminal (CI, a pipe): a line at start, every quarter, and the end
        start = time.perf_counter()
        marks = {max(1, round(total * q)) for q in (0.25, 0.5, 0.75)} if total else set()
        count = 0
        for item in iterable:
            self._check()
            yield item
            count += 1
            if self.enabled and (count in marks or count == total):
                el = time.perf_counter() - start
                rate = count / el if el > 0 else float("inf")
                eta = (total - count) / rate if total and rate > 0 else 0.0
                print(f"  {label}: {count}/{total or '?'} ({rate:.1f} {unit}/s, eta {eta:.0f} s)",
                      file=sys.stderr, flush=True)


def null_factory(iterable: Iterable, total: int | None = None, desc: str = "", unit: str = "it") -> Iterable:
    return iterable


def format_table(rows: list[list[Any]], header: list[str]) -> str:
    cols = [header] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cols) for i in range(len(header))]
    out = ["  ".join(h.ljust(w) for h, w in zip(header, widths)),
           "  ".join("-" * w for w in widths)]
    out += ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in cols[1:]]
    return "\n".join(out)

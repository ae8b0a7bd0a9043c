"""The stage contract: what a stage module declares and what `run` receives and returns.

A stage module in `stages/` declares

    VERSION: int                       # bump to invalidate every cached artifact of the stage
    INPUTS: tuple[str, ...]            # upstream stage names
    @dataclass(frozen=True)
    class Params: ...                  # defaults = the paper's values, a docstring under each field
    def run(params, inputs, ctx) -> Outputs

and optionally

    def raw_inputs(params) -> list[pathlib.Path]   # files whose content is part of the key

`run` is the method step and nothing else: no file I/O, no argument parsing, no caching. The
runner opens the upstream artifacts read-only (`inputs`), hands over a `Context` for progress and
device, and writes what `run` returns.

A params field whose metadata says `key=False` (a path, a worker count) stays out of the key:
`path: str = field(default="", metadata={"key": False})`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np


class StageError(Exception):
    """A clear, user-facing failure of a stage: bad input, a missing checkpoint, too few views.

    The message names the file or config key and what was expected. The runner prints it, writes
    no artifact, and exits non-zero.
    """


@dataclass
class Array:
    """An output array held in memory."""

    data: np.ndarray
    dims: tuple[str, ...]
    chunks: tuple[int, ...] | None = None  # default: one frame per chunk when dims[0] is a frame axis


@dataclass
class Stream:
    """An output array produced frame by frame, never whole in memory (e.g. per-view features)."""

    shape: tuple[int, ...]
    dtype: Any
    dims: tuple[str, ...]
    frames: Iterable[np.ndarray]  # yields shape[0] arrays, each of shape shape[1:]


FRAME_DIMS = ("view", "frame", "region", "test_view")


class Outputs:
    """What a stage returns: named arrays, JSON-able attributes and published files.

    `files` are written by the runner to `outputs/<scene>/` (report.html, metrics.json, ...), after
    the artifact itself is complete.
    """

    def __init__(self) -> None:
        self.arrays: dict[str, Array | Stream] = {}
        self.attrs: dict[str, Any] = {}
        self.files: dict[str, bytes] = {}

    def add(self, name: str, data: Any, dims: Sequence[str], chunks: Sequence[int] | None = None) -> None:
        arr = np.asarray(data)
        if arr.ndim != len(dims):
            raise ValueError(f"output {name!r}: {arr.ndim}-d array but dims {tuple(dims)}")
        self.arrays[name] = Array(arr, tuple(dims), tuple(chunks) if chunks else None)

    def stream(self, name: str, shape: Sequence[int], dtype: Any, dims: Sequence[str],
               frames: Iterable[np.ndarray]) -> None:
        if len(shape) != len(dims):
            raise ValueError(f"output {name!r}: shape {tuple(shape)} but dims {tuple(dims)}")
        self.arrays[name] = Stream(tuple(int(s) for s in shape), np.dtype(dtype), tuple(dims), frames)


class ArtifactView:
    """Read-only access to one artifact: `a["points"]` is a lazily read array, `a.attrs` a dict.

    `a["x"][:]` reads the whole array as numpy; `a["x"][i]` one frame. `a.strings("names")` gives a
    string array as a list of str.
    """

    def __init__(self, stage: str, key: str, arrays: Mapping[str, Any], attrs: Mapping[str, Any]):
        self.stage = stage
        self.key = key
        self._arrays = arrays
        self.attrs = dict(attrs)

    def __getitem__(self, name: str) -> Any:
        try:
            return self._arrays[name]
        except KeyError:
            raise KeyError(f"artifact {self.stage} has no array {name!r}; it has {sorted(self._arrays)}") from None

    def __contains__(self, name: str) -> bool:
        return name in self._arrays

    def names(self) -> list[str]:
        return sorted(self._arrays)

    def np(self, name: str) -> np.ndarray:
        return np.asarray(self[name][...])

    def strings(self, name: str) -> list[str]:
        return [str(s) for s in np.asarray(self[name][...]).tolist()]

    @property
    def params(self) -> dict:
        return dict(self.attrs.get("params", {}))


def memory_artifact(stage: str, outputs: Outputs, key: str = "memory") -> ArtifactView:
    """An ArtifactView over an Outputs object, for tests and for chaining stages in memory."""
    arrays: dict[str, Any] = {}
    for name, a in outputs.arrays.items():
        if isinstance(a, Stream):
            arrays[name] = np.stack([np.asarray(f, dtype=a.dtype) for f in a.frames]) if a.shape[0] else np.zeros(a.shape, a.dtype)
        else:
            arrays[name] = a.data
    return ArtifactView(stage, key, arrays, {"stage": stage, "key": key, **outputs.attrs})


class Inputs(Mapping[str, ArtifactView]):
    """The upstream artifacts of a stage (its declared inputs and their ancestors), by stage name."""

    def __init__(self, artifacts: Mapping[str, ArtifactView]):
        self._artifacts = dict(artifacts)

    def __getitem__(self, stage: str) -> ArtifactView:
        try:
            return self._artifacts[stage]
        except KeyError:
            raise KeyError(f"no input artifact {stage!r}; have {sorted(self._artifacts)}") from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._artifacts)

    def __len__(self) -> int:
        return len(self._artifacts)


class Context:
    """What a running stage may ask of the runner: progress reporting, the device, a log line."""

    def __init__(self, device: str = "cpu", threads: int | None = None,
                 progress_factory: Callable[..., Any] | None = None, log: Callable[[str], None] | None = None,
                 scene: str = ""):
        self.device = device
        self.threads = threads
        self.scene = scene
        # stage -> "cached" | "ran" for the stages of this run so far (the report shows it)
        self.stage_actions: dict[str, str] = {}
        self._progress_factory = progress_factory
        self._log = log or (lambda msg: None)

    def progress(self, iterable: Iterable | None = None, total: int | None = None, desc: str = "", unit: str = "it"):
        """Wrap an iterable (or count to `total`) with the runner's progress bar."""
        if iterable is None:
            iterable = range(int(total or 0))
        if total is None:
            try:
                total = len(iterable)  # type: ignore[arg-type]
            except TypeError:
                total = None
        if self._progress_factory is None:
            return iter(iterable)
        return self._progress_factory(iterable, total=total, desc=desc, unit=unit)

    def log(self, msg: str) -> None:
        self._log(msg)


def params_fields(params_cls: type) -> list[dataclasses.Field]:
    return list(dataclasses.fields(params_cls))


def key_params(params: Any) -> dict[str, Any]:
    """The params that enter the key: every field not marked `metadata={"key": False}`."""
    return {f.name: getattr(params, f.name) for f in dataclasses.fields(params) if f.metadata.get("key", True)}


__all__ = [
    "Array", "Stream", "Outputs", "ArtifactView", "Inputs", "Context", "StageError",
    "memory_artifact", "key_params", "params_fields", "field", "dataclass", "FRAME_DIMS",
]

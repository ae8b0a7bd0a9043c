"""The stage contract: what a stage module declares and what `run` receives and returns.

A stage module in `stages/` declares

    VERSION: int                       # bump to invalidate every cached artifact of the stage
    INPUTS: tuple[str, ...]            # upstream stage names: the only artifacts `run` can open
    @dataclass(frozen=True)
    class Params: ...                  # defaults = the paper's values, a docstring under each field
    def run(params, inputs, ctx) -> Outputs

and optionally

    def inputs_for(params) -> tuple[str, ...]      # the INPUTS these params read (a subset; the
                                                   # key covers only theirs, and the runner may
                                                   # run the stage beside the others)
    def raw_inputs(params) -> list[pathlib.Path]   # files whose content is part of the key
    def check_params(params) -> None               # cross-field rules; raise ValueError
    READS_GROUND_TRUTH = True                      # may open arrays marked ground truth

INPUTS are the truth: `inputs["x"]` for a stage x not in INPUTS is an error naming both stages,
and so is reading an array that an upstream stage marked as ground truth
(`out.add(..., ground_truth=True)`: labels, instance ids, and scores computed from them) from a
stage that does not declare READS_GROUND_TRUTH. A stage may read the provenance attributes (not
the arrays) of any ancestor with `inputs.provenance(name)` — e.g. their recorded durations.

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


class InputError(StageError):
    """A stage read what its declaration does not allow: an undeclared stage or ground truth."""


@dataclass
class Array:
    """An output array held in memory."""

    data: np.ndarray
    dims: tuple[str, ...]
    chunks: tuple[int, ...] | None = None  # default: one frame per chunk when dims[0] is a frame axis
    ground_truth: bool = False


@dataclass
class Stream:
    """An output array produced frame by frame, never whole in memory (e.g. per-view features)."""

    shape: tuple[int, ...]
    dtype: Any
    dims: tuple[str, ...]
    frames: Iterable[np.ndarray]  # yields shape[0] arrays, each of shape shape[1:]
    ground_truth: bool = False


GROUND_TRUTH_ATTR = "ground_truth_arrays"


class Outputs:
    """What a stage returns: named arrays, JSON-able attributes and published files.

    `files` are written by the runner to `outputs/<scene>/` (report.html, metrics.json, ...), after
    the artifact itself is complete.
    """

    def __init__(self) -> None:
        self.arrays: dict[str, Array | Stream] = {}
        self.attrs: dict[str, Any] = {}
        self.files: dict[str, bytes] = {}

    def add(self, name: str, data: Any, dims: Sequence[str], chunks: Sequence[int] | None = None,
            ground_truth: bool = False) -> None:
        """`ground_truth=True` marks labels, instance ids and what is computed from them: only
        stages that declare READS_GROUND_TRUTH can read the array."""
        arr = np.asarray(data)
        if arr.ndim != len(dims):
            raise ValueError(f"output {name!r}: {arr.ndim}-d array but dims {tuple(dims)}")
        self.arrays[name] = Array(arr, tuple(dims), tuple(chunks) if chunks else None, ground_truth)

    def stream(self, name: str, shape: Sequence[int], dtype: Any, dims: Sequence[str],
               frames: Iterable[np.ndarray], ground_truth: bool = False) -> None:
        if len(shape) != len(dims):
            raise ValueError(f"output {name!r}: shape {tuple(shape)} but dims {tuple(dims)}")
        self.arrays[name] = Stream(tuple(int(s) for s in shape), np.dtype(dtype), tuple(dims), frames,
                                   ground_truth)

    def ground_truth_names(self) -> list[str]:
        return sorted(n for n, a in self.arrays.items() if a.ground_truth)


class ArtifactView:
    """Read-only access to one artifact: `a["points"]` is a lazily read array, `a.attrs` a dict.

    `a["x"][:]` reads the whole array as numpy; `a["x"][i]` one frame. `a.strings("names")` gives a
    string array as a list of str.
    """

    def __init__(self, stage: str, key: str, arrays: Mapping[str, Any], attrs: Mapping[str, Any],
                 reader: str | None = None):
        self.stage = stage
        self.key = key
        self._arrays = arrays
        self.attrs = dict(attrs)
        # set when a stage that may not read ground truth holds this view
        self.reader = reader
        self.ground_truth = frozenset(self.attrs.get(GROUND_TRUTH_ATTR, ()))

    def fenced(self, reader: str) -> "ArtifactView":
        """This artifact as seen by `reader`, a stage that may not read ground truth."""
        return ArtifactView(self.stage, self.key, self._arrays, self.attrs, reader)

    def _hidden(self, name: str) -> bool:
        return self.reader is not None and name in self.ground_truth

    def __getitem__(self, name: str) -> Any:
        if self._hidden(name):
            raise InputError(f"stage {self.reader} read the ground-truth array {self.stage}/{name}, but it does "
                             f"not declare READS_GROUND_TRUTH; only the stages whose job it is read ground truth")
        try:
            return self._arrays[name]
        except KeyError:
            raise KeyError(f"artifact {self.stage} has no array {name!r}; it has {self.names()}") from None

    def __contains__(self, name: str) -> bool:
        return name in self._arrays and not self._hidden(name)

    def names(self) -> list[str]:
        return sorted(n for n in self._arrays if not self._hidden(n))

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
    return ArtifactView(stage, key, arrays, {"stage": stage, "key": key, **outputs.attrs,
                                             GROUND_TRUTH_ATTR: outputs.ground_truth_names()})


class Inputs(Mapping[str, ArtifactView]):
    """The artifacts of a stage's declared INPUTS, by stage name, and its ancestors' provenance.

    `reader` names the stage that holds them (for error messages); a reader that may not read
    ground truth gets fenced views (see ArtifactView).
    """

    def __init__(self, artifacts: Mapping[str, ArtifactView], reader: str | None = None,
                 provenance: Mapping[str, Mapping[str, Any]] | None = None,
                 ground_truth: bool = True, declared: Iterable[str] | None = None):
        self.reader = reader
        # the reader's INPUTS; reading a stage outside them is an InputError, not a KeyError
        self.declared = tuple(declared) if declared is not None else (tuple(artifacts) if reader else None)
        self._artifacts = {k: (v if ground_truth or reader is None else v.fenced(reader))
                           for k, v in artifacts.items()}
        self._provenance = dict(provenance or {})

    def __getitem__(self, stage: str) -> ArtifactView:
        try:
            return self._artifacts[stage]
        except KeyError:
            if self.declared is None or stage in self.declared:
                raise KeyError(f"no input artifact {stage!r}; have {sorted(self._artifacts)}") from None
            who = f"stage {self.reader}" if self.reader else "this stage"
            raise InputError(f"{who} read stage {stage!r}, which is not in its INPUTS "
                             f"(it declares {', '.join(self.declared) or 'none'})") from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._artifacts)

    def __len__(self) -> int:
        return len(self._artifacts)

    def __contains__(self, stage: object) -> bool:
        return stage in self._artifacts

    def provenance(self, stage: str | None = None) -> Any:
        """Root attributes (stage, key, duration_s, peak_rss_gb, ...) of an ancestor, or of all of
        them as {stage: attrs} in graph order; never arrays."""
        if stage is None:
            return dict(self._provenance)
        try:
            return dict(self._provenance[stage])
        except KeyError:
            raise InputError(f"{stage!r} is not an ancestor of {self.reader or 'this stage'}") from None


class Context:
    """What a running stage may ask of the runner: progress reporting, the device, a log line."""

    def __init__(self, device: str = "cpu", threads: int | None = None,
                 progress_factory: Callable[..., Any] | None = None, log: Callable[[str], None] | None = None,
                 scene: str = ""):
        self.device = device
        self.threads = threads
        self.scene = scene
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
    """The params that enter the key: every field not marked `metadata={"key": False}`, nested
    params (a building block's own config) as nested mappings."""
    def value(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return key_params(v)
        return v

    return {f.name: value(getattr(params, f.name)) for f in dataclasses.fields(params) if f.metadata.get("key", True)}


__all__ = [
    "Array", "Stream", "Outputs", "ArtifactView", "Inputs", "Context", "StageError",
    "memory_artifact", "key_params", "params_fields", "field", "dataclass", "InputError",
    "GROUND_TRUTH_ATTR",
]

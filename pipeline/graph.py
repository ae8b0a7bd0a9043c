"""The stage graph: which stages exist, what each reads, in which order they run."""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Callable, Iterable

from .keys import Closure, CodeIndex
from .project import Project, load_project


class GraphError(Exception):
    pass


@dataclass
class StageSpec:
    name: str
    module: ModuleType
    version: int
    inputs: tuple[str, ...]
    params_cls: type
    source_path: Path
    reads_ground_truth: bool = False

    @property
    def run(self) -> Callable:
        return self.module.run

    def inputs_for(self, params) -> tuple[str, ...]:
        """The INPUTS this params set reads: the module's `inputs_for(params)` (a subset of INPUTS,
        in INPUTS order), or all of INPUTS."""
        fn = getattr(self.module, "inputs_for", None)
        if fn is None:
            return self.inputs
        chosen = tuple(fn(params))
        extra = [i for i in chosen if i not in self.inputs]
        if extra:
            raise GraphError(f"stage module {self.source_path}: inputs_for() returned {extra}, "
                             f"which are not in its INPUTS {list(self.inputs)}")
        return tuple(i for i in self.inputs if i in chosen)

    def raw_inputs(self, params) -> list[Path]:
        fn = getattr(self.module, "raw_inputs", None)
        return [Path(p) for p in fn(params)] if fn else []

    @property
    def summary(self) -> str:
        doc = (self.module.__doc__ or "").strip().splitlines()
        return doc[0] if doc else ""


def _load_stage(package: str, name: str) -> StageSpec:
    module = importlib.import_module(f"{package}.{name}")
    missing = [attr for attr in ("VERSION", "INPUTS", "Params", "run") if not hasattr(module, attr)]
    if missing:
        raise GraphError(f"stage module {module.__file__} lacks {', '.join(missing)} (see pipeline/stage.py)")
    if not dataclasses.is_dataclass(module.Params):
        raise GraphError(f"{module.__file__}: Params must be a frozen dataclass")
    path = Path(module.__file__)
    return StageSpec(name, module, int(module.VERSION), tuple(module.INPUTS), module.Params,
                     path, bool(getattr(module, "READS_GROUND_TRUTH", False)))


class Graph:
    def __init__(self, stages: dict[str, StageSpec], skipped: dict[str, str] | None = None,
                 project: Project | None = None):
        self.stages = stages  # in topological order
        self.skipped = skipped or {}
        self.project = project
        self._code: CodeIndex | None = None

    @classmethod
    def load(cls, package: str | Project | None = None) -> "Graph":
        project = package if isinstance(package, Project) else load_project(package)
        package = project.package
        order = project.order
        stages: dict[str, StageSpec] = {}
        skipped: dict[str, str] = {}
        for name in order:
            if importlib.util.find_spec(f"{package}.{name}") is None:
                skipped[name] = "module not written yet"
                continue
            spec = _load_stage(package, name)
            absent = [i for i in spec.inputs if i not in stages]
            if absent:
                unknown = [i for i in absent if i not in order]
                if unknown:
                    raise GraphError(f"stage {name} reads unknown stage(s) {unknown}; known: {list(order)}")
                late = [i for i in absent if i not in skipped]
                if late:
                    raise GraphError(f"stage {name} reads {late}, which come later in {package}.ORDER")
                skipped[name] = f"needs {', '.join(absent)}"
                continue
            stages[name] = spec
        return cls(stages, skipped, project)

    def use_code_index(self, index: CodeIndex) -> None:
        self._code = index

    def code_index(self) -> CodeIndex:
        if self._code is None:
            self._code = CodeIndex(self.project.root, self.project.first_party)
        return self._code

    def closure(self, name: str) -> Closure:
        """The first-party code `name` runs (pipeline/keys.py says what that covers)."""
        return self.code_index().closure(self[name].module.__name__)

    def libraries(self, name: str) -> dict[str, str]:
        p = self.project
        return self.closure(name).libraries(p.numerics, p.always_libraries)

    def __contains__(self, name: str) -> bool:
        return name in self.stages

    def __getitem__(self, name: str) -> StageSpec:
        if name not in self.stages:
            why = self.skipped.get(name)
            if why:
                raise GraphError(f"stage {name!r} is not available: {why}")
            raise GraphError(f"unknown stage {name!r}; stages: {', '.join(self.stages)}")
        return self.stages[name]

    @property
    def names(self) -> list[str]:
        return list(self.stages)

    def ancestors(self, name: str, inputs: Callable[[str], Iterable[str]] | None = None) -> list[str]:
        """Every stage `name` reads, directly or not, in graph order; `inputs(stage)` gives a
        stage's edges (default: its INPUTS; a session passes the ones its params keep)."""
        inputs = inputs or (lambda n: self.stages[n].inputs)
        self[name]
        seen: set[str] = set()
        todo = list(inputs(name))
        while todo:
            n = todo.pop()
            if n not in seen:
                seen.add(n)
                todo.extend(inputs(n))
        return [n for n in self.stages if n in seen]

    def descendants(self, name: str, inputs: Callable[[str], Iterable[str]] | None = None) -> list[str]:
        """Every stage that reads `name`, directly or not, in graph order (`inputs` as above)."""
        inputs = inputs or (lambda n: self.stages[n].inputs)
        self[name]
        out: list[str] = []
        marked = {name}
        for n in self.stages:
            if n != name and any(i in marked for i in inputs(n)):
                marked.add(n)
                out.append(n)
        return out

    def text(self) -> str:
        lines = []
        width = max(len(n) for n in self.stages) if self.stages else 0
        for n, spec in self.stages.items():
            src = ", ".join(spec.inputs) if spec.inputs else "-"
            if hasattr(spec.module, "inputs_for"):
                src += "  (fewer by params: inputs_for)"
            gt = "  [reads ground truth]" if spec.reads_ground_truth else ""
            lines.append(f"{n:<{width}}  <- {src}{gt}\n{'':<{width}}     {spec.summary}")
        for n, why in self.skipped.items():
            lines.append(f"{n:<{width}}  (not in the graph: {why})")
        return "\n".join(lines)

    def mermaid(self) -> str:
        """Every edge the runner follows; stages that may read ground truth drawn as hexagons."""
        lines = ["graph LR"]
        for n, spec in self.stages.items():
            lines.append(f"  {n}{{{{{n}}}}}" if spec.reads_ground_truth else f"  {n}")
            for i in spec.inputs:
                lines.append(f"  {i} --> {n}")
        return "\n".join(lines)

    def markdown(self) -> str:
        """The graph as a Markdown table (what the README holds between its `dag` markers)."""
        rows = ["| stage | reads (INPUTS: every edge) | ground truth | what it is |", "|---|---|---|---|"]
        for n, spec in self.stages.items():
            reads = ", ".join(f"`{i}`" for i in spec.inputs) or "—"
            if hasattr(spec.module, "inputs_for"):
                reads += " (fewer by params: `inputs_for`)"
            rows.append(f"| `{n}` | {reads} | {'reads' if spec.reads_ground_truth else '—'} | "
                        f"{spec.summary.replace('|', '/')} |")
        return "\n".join(rows)

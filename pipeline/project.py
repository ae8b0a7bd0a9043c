"""The composition root's contract: what a project hands the core.

The core (`pipeline/`) knows no stage names, no section aliases, no frame-dimension names and no
commands. A project describes itself in its registry module (its composition root):

    STAGES_PACKAGE = "stages"               # where the stage modules live (default: the registry)
    ORDER = ("ingest", "sfm", ...)          # the stages, in the order data flows
    COMMANDS = ("apps.export", ...)         # modules with `register(app)`: extra CLI commands
    FIRST_PARTY = ("stages", "backends")    # top-level packages whose code enters the keys
    NUMERICS = {"cv2": "opencv-python-headless"}   # import name -> distribution whose version
                                                   # enters the key of a stage that imports it
    ALWAYS_LIBRARIES = ("numpy", "zarr")    # distributions in every key
    SECTION_ALIASES = {"scene": "ingest"}   # config section names that mean a stage
    FRAME_DIMS = ("view",)                  # leading dimension names stored one frame per chunk
    def resolve_device(requested) -> str    # optional: "auto" -> "cpu" / "cuda"

Every name but ORDER is optional. Which registry: the `ECONSG_STAGES` environment variable, else
the one an installed distribution names under the entry-point group `pipeline.registry`.
"""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Callable, Mapping

ENTRY_POINT_GROUP = "pipeline.registry"
ENV_VAR = "ECONSG_STAGES"


class ProjectError(Exception):
    pass


@dataclass(frozen=True)
class Project:
    package: str          # the package holding the stage modules
    registry: ModuleType
    order: tuple[str, ...]
    root: Path
    commands: tuple[str, ...] = ()
    first_party: tuple[str, ...] = ()
    numerics: Mapping[str, str] = field(default_factory=dict)
    always_libraries: tuple[str, ...] = ()
    section_aliases: Mapping[str, str] = field(default_factory=dict)
    frame_dims: tuple[str, ...] = ()
    resolve_device: Callable[[str], str] | None = None

    def section(self, stage: str) -> str:
        """The config section name users write for `stage` (its alias, if it has one)."""
        for alias, name in self.section_aliases.items():
            if name == stage:
                return alias
        return stage

    def stage_of(self, section: str) -> str:
        return self.section_aliases.get(section, section)


def default_package() -> str:
    name = os.environ.get(ENV_VAR)
    if name:
        return name
    from importlib.metadata import entry_points

    found = sorted({ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)})
    if len(found) == 1:
        return found[0]
    if not found:
        raise ProjectError(f"no stage registry: set {ENV_VAR}=<package> or install a project that "
                           f"names one under the entry-point group {ENTRY_POINT_GROUP!r}")
    raise ProjectError(f"several stage registries are installed ({', '.join(found)}); choose one with {ENV_VAR}")


_cache: dict[str, Project] = {}


def load_project(package: str | None = None) -> Project:
    package = package or default_package()
    if package in _cache:
        return _cache[package]
    try:
        registry = importlib.import_module(package)
    except ImportError as exc:
        raise ProjectError(f"cannot import the stage registry {package!r}: {exc}") from None
    if not hasattr(registry, "ORDER"):
        raise ProjectError(f"stage registry {package} ({registry.__file__}) has no ORDER")
    stages = str(getattr(registry, "STAGES_PACKAGE", package))
    top = stages.split(".")[0]
    root = Path(registry.__file__).resolve().parents[len(package.split(".")) - (0 if registry.__file__.endswith("__init__.py") else 1)]
    project = Project(
        package=stages, registry=registry, order=tuple(registry.ORDER), root=root,
        commands=tuple(getattr(registry, "COMMANDS", ())),
        first_party=tuple(getattr(registry, "FIRST_PARTY", (top,))),
        numerics=dict(getattr(registry, "NUMERICS", {})),
        # the core writes every artifact through numpy and zarr
        always_libraries=tuple(getattr(registry, "ALWAYS_LIBRARIES", ("numpy", "zarr"))),
        section_aliases=dict(getattr(registry, "SECTION_ALIASES", {})),
        frame_dims=tuple(getattr(registry, "FRAME_DIMS", ())),
        resolve_device=getattr(registry, "resolve_device", None),
    )
    _cache[package] = project
    return project

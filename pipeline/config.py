"""Scene configs: one YAML per scene, a section per stage, checked against each stage's Params.

```yaml
name: demo            # the scene name (cache/<name>, outputs/<name>); default: the file's stem
scene:                # the ingest stage's params (`ingest:` is accepted too)
  format: synthetic
splat_rgb:
  iterations: 1500
```

`--set stage.param=value` overrides a value; the value is read as YAML and type-checked against the
field's annotation. Unknown sections and keys are errors that list the valid ones.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .graph import Graph

SECTION_ALIASES = {"scene": "ingest"}
TOP_LEVEL = ("name", "description")


class ConfigError(Exception):
    pass


@dataclass
class Config:
    path: Path
    name: str
    sections: dict[str, dict[str, Any]] = field(default_factory=dict)
    description: str = ""


def load_config(path: str | Path) -> Config:
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"config file {path} does not exist")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping of sections, got {type(raw).__name__}")
    name = str(raw.pop("name", path.stem))
    description = str(raw.pop("description", ""))
    sections: dict[str, dict[str, Any]] = {}
    for section, values in raw.items():
        stage = SECTION_ALIASES.get(section, section)
        if values is None:
            values = {}
        if not isinstance(values, dict):
            raise ConfigError(f"{path}: section {section!r} must be a mapping of params")
        sections.setdefault(stage, {}).update(values)
    return Config(path, name, sections, description)


def _field_docs(cls: type) -> dict[str, str]:
    """The string literal under each dataclass field: its help text."""
    try:
        src = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    tree = ast.parse(src)
    docs: dict[str, str] = {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    for a, b in zip(body, body[1:] + [None]):
        if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr) \
                and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str):
            docs[a.target.id] = " ".join(b.value.value.split())
    return docs


def param_docs(cls: type) -> list[tuple[str, str, Any, str]]:
    """(name, type, default, help) for each field of a Params class."""
    hints = typing.get_type_hints(cls)
    docs = _field_docs(cls)
    out = []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        out.append((f.name, _type_name(hints.get(f.name, Any)), default, docs.get(f.name, "")))
    return out


def _type_name(tp: Any) -> str:
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def coerce(value: Any, tp: Any, where: str) -> Any:
    """Check `value` against annotation `tp`, converting where it is lossless (int -> float)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return coerce(value, a, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{where}: {value!r} does not match {_type_name(tp)}")
    if origin is typing.Literal:
        if value in args:
            return value
        raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(repr, args))}")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list ({_type_name(tp)}), got {value!r}")
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
            return tuple(coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        seq = [coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(seq) if origin is tuple else seq
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise ConfigError(f"{where}: {value!r} does not match {_type_name(tp)}")


def parse_override(text: str) -> tuple[str, str, Any]:
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(f"--set {text!r}: expected stage.param=value (e.g. confidence.tau1=0.5)")
    lhs, rhs = text.split("=", 1)
    stage, param = lhs.strip().split(".", 1)
    stage = SECTION_ALIASES.get(stage, stage)
    try:
        value = yaml.safe_load(rhs) if rhs.strip() else ""
    except yaml.YAMLError:
        value = rhs
    return stage, param.strip(), value


def resolve_params(graph: Graph, config: Config, overrides: list[str] | tuple[str, ...] = ()) -> dict[str, Any]:
    """A Params instance per stage of the graph, from defaults, the config and `--set` overrides."""
    values: dict[str, dict[str, Any]] = {s: dict(v) for s, v in config.sections.items()}
    for text in overrides:
        stage, param, value = parse_override(text)
        values.setdefault(stage, {})[param] = value
    known = set(graph.names) | set(graph.skipped)
    for stage in values:
        if stage not in known:
            raise ConfigError(f"{config.path}: unknown section {stage!r}; valid sections: "
                              f"{', '.join(['scene'] + [n for n in graph.names if n != 'ingest'])}")
    resolved: dict[str, Any] = {}
    for name, spec in graph.stages.items():
        cls = spec.params_cls
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls)}
        given = values.get(name, {})
        section = "scene" if name == "ingest" else name
        unknown = [k for k in given if k not in fields]
        if unknown:
            raise ConfigError(f"{config.path}: unknown key {section}.{unknown[0]}; valid keys of "
                              f"{section}: {', '.join(fields)}")
        kwargs = {k: coerce(v, hints.get(k, Any), f"{section}.{k}") for k, v in given.items()}
        try:
            params = cls(**kwargs)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{config.path}: section {section}: {exc}") from None
        check = getattr(spec.module, "check_params", None)
        if check is not None:
            check(params)
        resolved[name] = params
    return resolved

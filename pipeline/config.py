"""Scene configs: one YAML per scene, a section per stage, checked against each stage's Params.

```yaml
name: demo            # the scene name (cache/<name>, outputs/<name>); default: the file's stem
scene:                # the ingest stage's params (`ingest:` is accepted too)
  format: synthetic
splat_rgb:
  iterations: 1500
```

`--set stage.param=value` overrides a value (`stage.block.param=value` for a building block's
own config nested in the stage's Params); the value is read as YAML and type-checked against the
field's annotation. Unknown sections and keys are errors that list the valid ones.

Every value is checked when the config loads, before any stage runs: its type, `Literal` choices,
finiteness (NaN and inf are refused everywhere), the range a field declares in its metadata
(`field(default=0.45, metadata=between(0, 1))`, `metadata=positive()`, ...), then the stage
module's `check_params(params)` for rules across fields (it raises ValueError or StageError).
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

import math

import yaml

from .graph import Graph
from .stage import StageError

TOP_LEVEL = ("name", "description")


# --- declared ranges (field metadata) ---------------------------------------------------------

def between(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
            hi_open: bool = False, key: bool = True) -> dict:
    """Field metadata: the value must lie in [lo, hi] (open ends with lo_open / hi_open)."""
    return {"range": (lo, hi, lo_open, hi_open), "key": key}


def positive(key: bool = True) -> dict:
    return between(0, None, lo_open=True, key=key)


def non_negative(key: bool = True) -> dict:
    return between(0, None, key=key)


def unit(key: bool = True) -> dict:
    """A fraction or probability: [0, 1]."""
    return between(0, 1, key=key)


def one_of(*choices: Any, key: bool = True) -> dict:
    """Field metadata: the value must be one of `choices` (for a str field that is not a Literal)."""
    return {"choices": tuple(choices), "key": key}


def describe_range(rng: tuple) -> str:
    lo, hi, lo_open, hi_open = rng
    if lo is not None and hi is not None:
        return f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo:g}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {hi:g}"
    return "any"


def _check_range(value: Any, rng: tuple, where: str) -> None:
    lo, hi, lo_open, hi_open = rng
    items = value if isinstance(value, (list, tuple)) else [value]
    for v in items:
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            continue
        bad = (lo is not None and (v < lo or (lo_open and v == lo))) or \
              (hi is not None and (v > hi or (hi_open and v == hi)))
        if bad:
            raise ConfigError(f"{where}: {value!r} is out of range; expected {describe_range(rng)}")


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
    if not path.is_file():
        raise ConfigError(f"config {path} is not a file")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping of sections, got {type(raw).__name__}")
    name = str(raw.pop("name", path.stem))
    description = str(raw.pop("description", ""))
    sections: dict[str, dict[str, Any]] = {}
    for section, values in raw.items():
        if not isinstance(section, str):
            raise ConfigError(f"{path}: section name {section!r} is not a string")
        if values is None:
            values = {}
        if not isinstance(values, dict):
            raise ConfigError(f"{path}: section {section!r} must be a mapping of params")
        sections.setdefault(section, {}).update(values)
    if not name or "/" in name or name.startswith("."):
        raise ConfigError(f"{path}: name {name!r} must be a plain folder name (no '/', not starting with '.')")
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
            if not math.isfinite(float(value)):
                raise ConfigError(f"{where}: expected a finite number, got {value!r}")
            return float(value)
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping of {tp.__name__} params, got {value!r}")
        return build_params(tp, value, where)
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise ConfigError(f"{where}: {value!r} does not match {_type_name(tp)}")


def build_params(cls: type, given: dict[str, Any], where: str, base: Any = None, module: Any = None) -> Any:
    """An instance of the Params dataclass `cls` from `given` (nested mappings for nested params),
    over the defaults (or over `base`, an instance), every value checked."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in given if k not in fields]
    if unknown:
        raise ConfigError(f"unknown key {where}.{unknown[0]}; valid keys of {where}: {', '.join(fields)}")
    kwargs = {}
    for k, v in given.items():
        tp = hints.get(k, Any)
        if dataclasses.is_dataclass(tp) and isinstance(v, dict):
            current = getattr(base, k) if base is not None else _default(fields[k])
            kwargs[k] = build_params(tp, v, f"{where}.{k}", current)
        else:
            kwargs[k] = coerce(v, tp, f"{where}.{k}")
    try:
        params = dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
    check_values(params, where, module)
    return params


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def declared_rules(cls: type, module: Any = None) -> dict[str, dict]:
    """{field: {"range": ..., "choices": ...}} from the fields' metadata, the class's `RANGES`
    attribute and (for a stage's Params) its module's `RANGES` mapping."""
    rules: dict[str, dict] = {}
    for source in (getattr(module, "RANGES", None), cls.__dict__.get("RANGES")):
        for name, meta in (source or {}).items():
            rules.setdefault(name, {}).update(meta)
    for f in dataclasses.fields(cls):
        for k in ("range", "choices"):
            if k in f.metadata:
                rules.setdefault(f.name, {})[k] = f.metadata[k]
    unknown = set(rules) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ConfigError(f"{cls.__module__}.{cls.__name__}: RANGES names unknown fields {sorted(unknown)}")
    return rules


def check_values(params: Any, where: str, module: Any = None) -> None:
    """Finiteness, declared ranges and choices of every field (defaults included)."""
    rules = declared_rules(type(params), module)
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{where}.{f.name}: expected a finite number, got {value!r}")
        rule = rules.get(f.name, {})
        if "range" in rule:
            _check_range(value, rule["range"], f"{where}.{f.name}")
        if "choices" in rule and value not in rule["choices"]:
            raise ConfigError(f"{where}.{f.name}: {value!r} is not one of {', '.join(map(repr, rule['choices']))}")


def parse_override(text: str) -> tuple[str, str, Any]:
    """'stage.param=value' -> (stage section, param — dotted for nested params —, value)."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(f"--set {text!r}: expected stage.param=value (e.g. confidence.tau1=0.5)")
    lhs, rhs = text.split("=", 1)
    stage, param = lhs.strip().split(".", 1)
    try:
        value = yaml.safe_load(rhs) if rhs.strip() else ""
    except yaml.YAMLError:
        value = rhs
    return stage, param.strip(), value


def _set_nested(values: dict, dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    for p in parts[:-1]:
        nxt = values.get(p)
        if not isinstance(nxt, dict):
            nxt = {}
            values[p] = nxt
        values = nxt
    values[parts[-1]] = value


def resolve_params(graph: Graph, config: Config, overrides: list[str] | tuple[str, ...] = ()) -> dict[str, Any]:
    """A Params instance per stage of the graph, from defaults, the config and `--set` overrides."""
    import copy

    project = graph.project
    values: dict[str, dict[str, Any]] = {}
    for sec, v in config.sections.items():
        values.setdefault(project.stage_of(sec), {}).update(copy.deepcopy(v))
    for text in overrides:
        stage, param, value = parse_override(text)
        _set_nested(values.setdefault(project.stage_of(stage), {}), param, value)
    known = set(graph.names) | set(graph.skipped)
    for stage in values:
        if stage not in known:
            raise ConfigError(f"{config.path}: unknown section {project.section(stage)!r}; valid sections: "
                              f"{', '.join(project.section(n) for n in graph.names)}")
    resolved: dict[str, Any] = {}
    for name, spec in graph.stages.items():
        section = project.section(name)
        try:
            params = build_params(spec.params_cls, values.get(name, {}), section, module=spec.module)
        except ConfigError as exc:
            raise ConfigError(f"{config.path}: {exc}") from None
        check = getattr(spec.module, "check_params", None)
        if check is not None:
            try:
                check(params)
            except (ValueError, TypeError, StageError) as exc:
                raise ConfigError(f"{config.path}: {exc}") from None
        resolved[name] = params
    return resolved

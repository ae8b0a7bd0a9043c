"""Suites: many scene runs in one command (`econsg run a.yaml b.yaml`, `econsg run --suite s.yaml`).

A suite file crosses scene configs with rows of `--set` overrides:

```yaml
configs: [configs/demo.yaml, configs/room0.yaml]   # relative to the working folder or this file
until: report            # optional, for every row
rows:                    # optional; none = one row of the configs as they are
  - name: full           # no overrides: the plain `latest` pointers
  - name: w/o CRR
    set: [assign.crr=false]
    until: evaluate      # optional, this row only
    variant: ablation-w-o-crr   # optional; default "suite-<name>" for a row with overrides
```

Every (config, row) is one `Job`; all jobs go through one executor and one closing table.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import yaml

ROW_KEYS = ("name", "set", "until", "only", "variant", "force")
TOP_KEYS = ("configs", "rows", "until", "description")


class SuiteError(Exception):
    pass


@dataclass
class SuiteRow:
    name: str
    overrides: list[str] = field(default_factory=list)
    until: str | None = None
    only: str | None = None
    variant: str = ""
    force: list[str] = field(default_factory=list)


@dataclass
class Suite:
    path: Path | None
    configs: list[Path]
    rows: list[SuiteRow]


def slug(name: str) -> str:
    s = "".join(c if c.isalnum() else "-" for c in name.lower())
    return "-".join(p for p in s.split("-") if p)


def _strings(value: Any, where: str) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise SuiteError(f"{where}: expected a list of strings, got {value!r}")
    return list(value)


def load_suite(path: str | Path) -> Suite:
    path = Path(path)
    if not path.exists():
        raise SuiteError(f"suite file {path} does not exist")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise SuiteError(f"{path}: not valid YAML: {str(exc).splitlines()[0]}") from None
    if not isinstance(raw, dict):
        raise SuiteError(f"{path}: expected a mapping with configs: and rows:")
    unknown = [k for k in raw if k not in TOP_KEYS]
    if unknown:
        raise SuiteError(f"{path}: unknown key {unknown[0]!r}; valid keys: {', '.join(TOP_KEYS)}")
    configs = []
    for c in _strings(raw.get("configs"), f"{path}: configs"):
        p = Path(c)
        if not p.exists() and (path.parent / c).exists():
            p = path.parent / c
        if not p.exists():
            raise SuiteError(f"{path}: configs: {c} does not exist")
        configs.append(p)
    if not configs:
        raise SuiteError(f"{path}: configs: expected at least one scene config")
    until = raw.get("until")
    rows_raw = raw.get("rows") or [{"name": "default"}]
    if not isinstance(rows_raw, list):
        raise SuiteError(f"{path}: rows: expected a list of rows")
    rows, names = [], set()
    for i, r in enumerate(rows_raw):
        where = f"{path}: rows[{i}]"
        if not isinstance(r, dict):
            raise SuiteError(f"{where}: expected a mapping with name: and set:")
        bad = [k for k in r if k not in ROW_KEYS]
        if bad:
            raise SuiteError(f"{where}: unknown key {bad[0]!r}; valid keys: {', '.join(ROW_KEYS)}")
        name = str(r.get("name") or f"row{i}")
        if name in names:
            raise SuiteError(f"{where}: row name {name!r} used twice")
        names.add(name)
        overrides = _strings(r.get("set"), f"{where}.set")
        variant = r.get("variant")
        if variant is None:
            variant = f"suite-{slug(name)}" if overrides else ""
        rows.append(SuiteRow(name, overrides, r.get("until", until), r.get("only"), str(variant),
                             _strings(r.get("force"), f"{where}.force")))
    return Suite(path, configs, rows)


def inline_suite(configs: Sequence[str | Path], overrides: Sequence[str] = (), until: str | None = None,
                 only: str | None = None, variant: str = "", force: Sequence[str] = ()) -> Suite:
    for c in configs:
        if not Path(c).exists():
            raise SuiteError(f"config file {c} does not exist")
    return Suite(None, [Path(c) for c in configs],
                 [SuiteRow("", list(overrides), until, only, variant, list(force))])


def dump_suite(configs: Sequence[str | Path], rows: Sequence[SuiteRow]) -> str:
    doc = {"configs": [str(c) for c in configs],
           "rows": [{k: v for k, v in (("name", r.name), ("set", r.overrides), ("until", r.until),
                                        ("variant", r.variant)) if v not in (None, [], "")} | {"variant": r.variant}
                    for r in rows]}
    return yaml.safe_dump(doc, sort_keys=False, allow_unicode=True)


def jobs(suite: Suite, session_factory) -> list:
    """A Job per (config, row); `session_factory(config, overrides)` builds the Session."""
    from .executors import Job

    out = []
    for cfg in suite.configs:
        for row in suite.rows:
            s = session_factory(cfg, row.overrides)
            out.append(Job(s, row.until, row.only, row.force, row.variant, row.name))
    return out

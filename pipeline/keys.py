"""Cache keys: what makes two runs of a stage the same run.

The rule (pinned by tests/pipeline/test_keys.py with golden values):

    key = sha256(canonical_json({
        "scheme": KEY_SCHEME,            # bump when this rule changes
        "stage": name, "version": VERSION,
        "source": normalised source hash of stages/<name>.py,
        "params": the stage's resolved params (fields marked key=False left out),
        "inputs": {upstream stage: its key},
        "files": [content hash of each raw input file, in the stage's order],
    }))

Canonical JSON: sorted keys, no whitespace, floats as repr, NaN/inf and sets refused, tuples as
lists. The source hash is taken over the module's AST with docstrings removed, so editing code
changes the key and reformatting or editing comments does not. Paths, device and worker counts stay
out of the key; a raw file enters by its content only (size + mtime decide when to re-hash).
"""

from __future__ import annotations

import ast
import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any, Iterable, Mapping

KEY_SCHEME = 1


class CanonicalError(ValueError):
    """A value that has no canonical form (NaN, a set, an object)."""


def _canonical(value: Any, where: str) -> Any:
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise CanonicalError(f"{where}: {value!r} has no canonical JSON form (NaN/inf are refused)")
        return value
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise CanonicalError(f"{where}: mapping key {k!r} is not a string")
            out[k] = _canonical(v, f"{where}.{k}")
        return out
    if isinstance(value, (list, tuple)):
        return [_canonical(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, (set, frozenset)):
        raise CanonicalError(f"{where}: sets have no order and are refused; use a sorted list")
    # numpy scalars without importing numpy
    if hasattr(value, "item") and callable(value.item):
        return _canonical(value.item(), where)
    raise CanonicalError(f"{where}: {type(value).__name__} has no canonical JSON form")


def canonical_json(value: Any) -> str:
    """Deterministic JSON text of a params-like value."""
    return json.dumps(_canonical(value, "value"), sort_keys=True, separators=(",", ":"),
                      allow_nan=False, ensure_ascii=False)


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if not isinstance(body, list):
            continue
        kept = [stmt for stmt in body
                if not (isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant)
                        and isinstance(stmt.value.value, str))]
        # a body may not be empty: a docstring-only function keeps a `pass`
        node.body = kept or [ast.Pass()]
    return tree


def source_hash(source: str) -> str:
    """Hash of Python source that ignores comments, docstrings and formatting."""
    tree = _strip_docstrings(ast.parse(source))
    return sha256_text(ast.dump(tree, annotate_fields=True, include_attributes=False))


def file_source_hash(path: Path) -> str:
    return source_hash(Path(path).read_text(encoding="utf-8"))


def stage_key(stage: str, version: int, source: str, params: Mapping[str, Any],
              inputs: Mapping[str, str], files: Iterable[str] = ()) -> str:
    payload = {
        "scheme": KEY_SCHEME,
        "stage": stage,
        "version": int(version),
        "source": source,
        "params": dict(params),
        "inputs": dict(inputs),
        "files": list(files),
    }
    return sha256_text(canonical_json(payload))


class FileFingerprints:
    """Content hashes of raw input files, re-hashed only when size or mtime changed.

    The memo lives in one JSON file in the cache root; losing it only costs re-hashing.
    """

    def __init__(self, memo_path: Path | None):
        self.memo_path = memo_path
        self._memo: dict[str, list] = {}
        self._dirty = False
        if memo_path is not None and memo_path.exists():
            try:
                self._memo = json.loads(memo_path.read_text())
            except (OSError, ValueError):
                self._memo = {}

    def content_hash(self, path: Path) -> str:
        path = Path(path)
        st = path.stat()
        ident = str(path.resolve())
        hit = self._memo.get(ident)
        if hit and hit[0] == st.st_size and hit[1] == st.st_mtime_ns:
            return hit[2]
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        digest = h.hexdigest()
        self._memo[ident] = [st.st_size, st.st_mtime_ns, digest]
        self._dirty = True
        return digest

    def save(self) -> None:
        if not self._dirty or self.memo_path is None:
            return
        self.memo_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.memo_path.with_name(f".{self.memo_path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(self._memo))
        os.replace(tmp, self.memo_path)
        self._dirty = False

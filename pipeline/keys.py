"""Cache keys: what makes two runs of a stage the same run.

The rule (pinned by tests/pipeline/test_keys.py with golden values):

    key = sha256(canonical_json({
        "scheme": KEY_SCHEME,            # bump when this rule changes
        "stage": name, "version": VERSION,
        "code": {relative path: normalised hash} of every first-party file the stage runs,
        "libraries": {distribution: version} of the numerics-changing libraries it imports,
        "params": the stage's resolved params (fields marked key=False left out),
        "inputs": {upstream stage: its key},
        "files": [content hash of each raw input file, in the stage's order],
    }))

What "the code a stage runs" is (`CodeIndex.closure`):
- the stage module and every first-party module it imports, transitively, found by reading the
  import statements of each file's AST — anywhere in the file, so an import inside a function
  (how heavy libraries and back-ends are imported here) counts. `import a.b` brings `a/__init__`
  and `a/b`; `from a import b` brings `a/b` too when it is a module; relative imports resolve
  against the importing package. First-party means the top-level packages the project names
  (`FIRST_PARTY` in its registry); everything else is a library.
- for Python files: the AST with docstrings removed (comments and formatting never reach it);
- native code: a first-party module that builds an extension declares, as literals,
  `NATIVE_SOURCES = ("csrc/x.cpp", "csrc/x.h", ...)` (paths relative to the module) and
  `NATIVE_FLAGS = ("-O3", ...)`; each source enters by its text with comments removed and white
  space folded, and the flags as a list;
- libraries: the project's numerics map (`NUMERICS` in its registry: import name ->
  distribution, e.g. cv2 -> opencv-python-headless) picks, among the third-party top-level modules
  the closure imports, those whose version enters the key; `ALWAYS_LIBRARIES` (numpy, zarr: every
  artifact is written through them) enter every key.

What it still does not see (said in the README too):
- imports made by string at run time (`importlib.import_module(name)`) — a plug-in chosen by
  name must also be imported statically by the module that chooses it;
- code reached through a library (a callback registered elsewhere), data files read by code
  (they enter only as a stage's `raw_inputs`), environment variables;
- the core (`pipeline/`): the runner, store and this file are a library to the stages; a change in
  how they write artifacts bumps KEY_SCHEME;
- compiler and CPU: the extension is built with -march=native; the machine stays out of the key,
  like device and worker counts. Paths stay out too: files enter by their path relative to the
  project root, raw inputs by content only (size + mtime decide when to re-hash).

Canonical JSON: sorted keys, no whitespace, floats as repr, NaN/inf and sets refused, tuples as
lists.
"""

from __future__ import annotations

import ast
import hashlib
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

from .atomic import write_atomic

KEY_SCHEME = 2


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
    if hasattr(value, "__dataclass_fields__"):  # nested params
        import dataclasses

        return _canonical({f.name: getattr(value, f.name) for f in dataclasses.fields(value)
                           if f.metadata.get("key", True)}, where)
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


def _tree_hash(tree: ast.AST) -> str:
    return sha256_text(ast.dump(_strip_docstrings(tree), annotate_fields=True, include_attributes=False))


def source_hash(source: str) -> str:
    """Hash of Python source that ignores comments, docstrings and formatting."""
    return _tree_hash(ast.parse(source))


def file_source_hash(path: Path) -> str:
    return source_hash(Path(path).read_text(encoding="utf-8"))


_C_TOKENS = re.compile(r'//[^\n]*|/\*.*?\*/|"(?:\\.|[^"\\\n])*"|\'(?:\\.|[^\'\\\n])*\'', re.S)


def native_source_hash(text: str) -> str:
    """Hash of C/C++ source that ignores comments, blank lines and runs of white space outside
    string and character literals (line breaks are kept: the preprocessor reads lines)."""
    out: list[str] = []
    pos = 0
    for m in _C_TOKENS.finditer(text):
        out.append(re.sub(r"[ \t\f\v]+", " ", text[pos:m.start()]))
        tok = m.group(0)
        out.append("" if tok.startswith("//") else " " if tok.startswith("/*") else tok)
        pos = m.end()
    out.append(re.sub(r"[ \t\f\v]+", " ", text[pos:]))
    lines = (line.strip() for line in "".join(out).splitlines())
    return sha256_text("\n".join(line for line in lines if line))


def stage_key(stage: str, version: int, code: Mapping[str, str] | str, params: Mapping[str, Any],
              inputs: Mapping[str, str], files: Iterable[str] = (),
              libraries: Mapping[str, str] | None = None) -> str:
    payload = {
        "scheme": KEY_SCHEME,
        "stage": stage,
        "version": int(version),
        "code": dict(code) if isinstance(code, Mapping) else {"<source>": code},
        "libraries": dict(libraries or {}),
        "params": dict(params),
        "inputs": dict(inputs),
        "files": list(files),
    }
    return sha256_text(canonical_json(payload))


# --- the code a stage runs ---------------------------------------------------------------------

@dataclass
class _FileInfo:
    hash: str
    imports: list[str]          # absolute dotted names (candidates; resolved against the tree)
    native: list[str] = field(default_factory=list)   # NATIVE_SOURCES relative to the file
    flags: list[str] = field(default_factory=list)


def _scan_python(path: Path, module: str, is_package: bool) -> _FileInfo:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    imports: list[str] = []
    native: list[str] = []
    flags: list[str] = []
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imports.extend(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".") if package else []
                up = node.level - 1
                base_parts = parts[: len(parts) - up] if up else parts
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            if base:
                imports.append(base)
                imports.extend(f"{base}.{a.name}" for a in node.names if a.name != "*")
    for node in tree.body:  # module-level literals only
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            name = node.targets[0].id
            if name in ("NATIVE_SOURCES", "NATIVE_FLAGS"):
                try:
                    value = [str(v) for v in ast.literal_eval(node.value)]
                except (ValueError, TypeError, SyntaxError):
                    raise ValueError(f"{path}: {name} must be a literal tuple of strings") from None
                (native if name == "NATIVE_SOURCES" else flags).extend(value)
    return _FileInfo(_tree_hash(tree), sorted(set(imports)), native, flags)


@dataclass
class Closure:
    """What one stage runs: first-party files with their hashes, and third-party modules."""

    code: dict[str, str]
    third_party: set[str]

    def libraries(self, numerics: Mapping[str, str], always: Iterable[str] = ()) -> dict[str, str]:
        import importlib.metadata

        dists = {numerics[m] for m in self.third_party if m in numerics} | set(always)
        out = {}
        for d in sorted(dists):
            try:
                out[d] = importlib.metadata.version(d)
            except importlib.metadata.PackageNotFoundError:
                pass
        return out


class CodeIndex:
    """Normalised hashes and import lists of a project's files, memoised by size + mtime.

    `root` is the folder that holds the first-party top-level packages; the memo is one JSON file
    (losing it only costs re-parsing).
    """

    def __init__(self, root: Path, first_party: Iterable[str], memo_path: Path | None = None):
        self.root = Path(root).resolve()
        self.first_party = tuple(first_party)
        self.memo_path = memo_path
        self._memo: dict[str, list] = _load_memo(memo_path)
        self._dirty = False
        self._info: dict[str, _FileInfo] = {}
        self._closures: dict[str, Closure] = {}

    def _module_file(self, dotted: str) -> tuple[Path, bool] | None:
        rel = Path(*dotted.split("."))
        pkg = self.root / rel / "__init__.py"
        if pkg.is_file():
            return pkg, True
        mod = self.root / rel.with_suffix(".py")
        if mod.is_file():
            return mod, False
        return None

    def _rel(self, path: Path) -> str:
        return path.resolve().relative_to(self.root).as_posix()

    def _scan(self, path: Path, module: str, is_package: bool) -> _FileInfo:
        rel = self._rel(path)
        if rel in self._info:
            return self._info[rel]
        st = path.stat()
        hit = self._memo.get(rel)
        if hit and hit[0] == st.st_size and hit[1] == st.st_mtime_ns and hit[2] == module:
            info = _FileInfo(hit[3], list(hit[4]), list(hit[5]), list(hit[6]))
        else:
            info = _scan_python(path, module, is_package)
            self._memo[rel] = [st.st_size, st.st_mtime_ns, module, info.hash, info.imports,
                               info.native, info.flags]
            self._dirty = True
        self._info[rel] = info
        return info

    def _native_hash(self, path: Path) -> str:
        rel = self._rel(path)
        st = path.stat()
        hit = self._memo.get(rel)
        if hit and hit[0] == st.st_size and hit[1] == st.st_mtime_ns and hit[2] == "<native>":
            return hit[3]
        digest = native_source_hash(path.read_text(encoding="utf-8", errors="replace"))
        self._memo[rel] = [st.st_size, st.st_mtime_ns, "<native>", digest, [], [], []]
        self._dirty = True
        return digest

    def closure(self, module: str) -> Closure:
        """Every first-party file that importing and running `module` can execute."""
        if module in self._closures:
            return self._closures[module]
        code: dict[str, str] = {}
        third: set[str] = set()
        seen: set[str] = set()
        todo = [module]
        while todo:
            dotted = todo.pop()
            if dotted in seen:
                continue
            seen.add(dotted)
            top = dotted.split(".")[0]
            if top not in self.first_party:
                third.add(top)
                continue
            # importing a.b.c runs a/__init__ and a/b/__init__ first
            parts = dotted.split(".")
            for i in range(1, len(parts)):
                todo.append(".".join(parts[:i]))
            found = self._module_file(dotted)
            if found is None:
                continue  # `from pkg import name` where name is not a module
            path, is_package = found
            info = self._scan(path, dotted, is_package)
            code[self._rel(path)] = info.hash
            todo.extend(info.imports)
            if info.native:
                for src in info.native:
                    p = (path.parent / src)
                    if not p.is_file():
                        raise ValueError(f"{path}: NATIVE_SOURCES names {src}, which does not exist")
                    code[self._rel(p)] = self._native_hash(p)
                code[self._rel(path) + "#flags"] = sha256_text(canonical_json(info.flags))
        result = Closure(dict(sorted(code.items())), third)
        self._closures[module] = result
        return result

    def save(self) -> None:
        if self._dirty and _save_memo(self.memo_path, self._memo):
            self._dirty = False


def code_changes(old: Mapping[str, str], new: Mapping[str, str]) -> list[str]:
    """Human-readable differences of two `code` maps: 'gaussians/train.py changed'."""
    out = []
    for path in sorted(set(old) | set(new)):
        a, b = old.get(path), new.get(path)
        if a == b:
            continue
        shown = path.replace("#flags", " (build flags)")
        if a is None:
            out.append(f"{shown} added")
        elif b is None:
            out.append(f"{shown} no longer used")
        else:
            out.append(f"{shown} changed")
    return out


def _load_memo(path: Path | None) -> dict:
    if path is None or not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _save_memo(path: Path | None, memo: dict) -> bool:
    """Write a memo atomically; False when it cannot be written (a memo is an optimisation: a
    read-only cache only costs re-hashing)."""
    if path is None:
        return False
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, json.dumps(memo))
    except OSError:
        return False
    return True


class FileFingerprints:
    """Content hashes of raw input files, re-hashed only when size or mtime changed.

    The memo lives in one JSON file in the cache root; losing it only costs re-hashing.
    """

    def __init__(self, memo_path: Path | None):
        self.memo_path = memo_path
        self._memo: dict[str, list] = _load_memo(memo_path)
        self._dirty = False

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
        if self._dirty and _save_memo(self.memo_path, self._memo):
            self._dirty = False

"""Atomic file writes: the bytes go to a temporary sibling unique to this call, then one
`os.replace` puts them in place, so a reader sees the old file or the new one, never half of one.

The temporary name carries the process id (so `Store.clean_stale_temporaries` can tell a killed
writer's leftovers) and a random token: two threads of one process — two Dask clients, an
in-process LocalCluster's workers, the viewer's callbacks — never share a temporary file.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path


def token() -> str:
    """`<pid>.<random>`: unique to this call; the pid comes first and is what cleanup reads."""
    return f"{os.getpid()}.{uuid.uuid4().hex[:10]}"


def pid_of(token_text: str) -> int:
    """The writer's pid from a `token()` (or a bare pid, the older form); -1 when unreadable."""
    try:
        return int(token_text.split(".", 1)[0])
    except ValueError:
        return -1


def temp_sibling(path: Path) -> Path:
    """A hidden temporary name beside `path`, unique to this call."""
    return path.with_name(f".{path.name}.{token()}.tmp")


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write `data` to `path` atomically (bytes as they are, text as UTF-8)."""
    path = Path(path)
    tmp = temp_sibling(path)
    try:
        if isinstance(data, str):
            tmp.write_text(data, encoding="utf-8")
        else:
            tmp.write_bytes(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise

"""Output folders of queries, edits and exports: a readable slug plus a short hash of the request.

Two requests that differ in their text or any option get different folders, even when their texts
reduce to the same slug ("Sofa!" and "sofa?"); the same request gets the same folder again. Each
folder holds `request.json` (the text and options that made it), so a folder is never taken over by
another request: should two requests' short hashes ever collide, the second gets the full hash.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any, Mapping

REQUEST = "request.json"
SHORT = 8
"""Hex digits of the hash in a folder name (the full sha256 when those collide)."""


def slug(text: str) -> str:
    """A file-name-safe, readable form of `text` (lower case, runs of other characters as `_`)."""
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:60] or "query"


def request_hash(text: str, options: Mapping[str, Any]) -> str:
    """sha256 of the canonical JSON of (text, options)."""
    from pipeline.keys import canonical_json

    return hashlib.sha256(canonical_json({"text": text, "options": dict(options)}).encode()).hexdigest()


def output_folder(base: Path, text: str, options: Mapping[str, Any], prefix: str = "") -> Path:
    """`base/<prefix><slug>-<hash>`, created, with its `request.json`; never another request's."""
    from pipeline.keys import canonical_json

    record = json.loads(canonical_json({"text": text, "options": dict(options)}))
    digest = request_hash(text, options)
    for length in (SHORT, len(digest)):
        folder = Path(base) / f"{prefix}{slug(text)}-{digest[:length]}"
        meta = folder / REQUEST
        try:
            if json.loads(meta.read_text()) != record:
                continue  # another request's folder
        except FileNotFoundError:
            folder.mkdir(parents=True, exist_ok=True)
            tmp = folder / f".{REQUEST}.{os.getpid()}.tmp"
            tmp.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
            os.replace(tmp, meta)
        except (OSError, ValueError):
            continue  # unreadable: leave it alone
        return folder
    raise OSError(f"{base}: no free output folder for {text!r} (every candidate belongs to another request)")

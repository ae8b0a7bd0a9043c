"""Checksum manifests of artifacts: what the store writes last, and what status / verify / the runner check.

Every artifact holds `manifest.json`: the size and CRC-32 of every file (object) in it — each
array's `zarr.json` and chunks, and the root `zarr.json` with the attributes. The store writes it
as the last step before the rename that publishes the artifact, so an artifact under its final
name without a manifest was damaged (or predates manifests) and is not trusted.

Two depths of check:
- `check(files)`: cheap — the manifest parses, every file it lists is there with its size, every
  metadata document parses. Catches deleted, truncated and overwritten files; what `status` and
  the runner run before they trust an artifact (no chunk is read).
- `check(files, deep=True)`: also the CRC-32 of every file — catches a flipped byte. `verify`.

The functions take an `ArtifactFiles`: a local folder (`LocalFiles`, fast path with os.stat) or
any zarr 3 store (`StoreFiles`, e.g. an object store), so the same logic serves every backend.
"""

from __future__ import annotations

import json
import os
import zlib
from dataclasses import dataclass
from pathlib import Path

from .atomic import write_atomic
from typing import Any, Iterable, Protocol

MANIFEST = "manifest.json"
FORMAT = "econsg-manifest"
VERSION = 1
METADATA = "zarr.json"


class ArtifactFiles(Protocol):
    """The files of one artifact, by '/'-separated key relative to its root."""

    def sizes(self) -> dict[str, int]: ...
    def size(self, key: str) -> int | None: ...
    def sizes_of(self, keys: Iterable[str]) -> dict[str, int | None]: ...
    def read(self, key: str) -> bytes | None: ...
    def write(self, key: str, data: bytes) -> None: ...


class LocalFiles:
    """An artifact folder on a local (or mounted) file system."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def sizes(self) -> dict[str, int]:
        out: dict[str, int] = {}

        def walk(folder: str, prefix: str) -> None:
            with os.scandir(folder) as entries:
                for e in entries:
                    if e.is_dir(follow_symlinks=False):
                        walk(e.path, prefix + e.name + "/")
                    else:
                        try:
                            out[prefix + e.name] = e.stat().st_size
                        except OSError:
                            pass

        try:
            walk(str(self.root), "")
        except OSError:
            pass
        return out

    def size(self, key: str) -> int | None:
        try:
            return os.stat(f"{self.root}/{key}").st_size
        except (OSError, ValueError):
            return None

    def sizes_of(self, keys: Iterable[str]) -> dict[str, int | None]:
        return {k: self.size(k) for k in keys}  # one stat each beats walking the chunk folders

    def read(self, key: str) -> bytes | None:
        try:
            with open(f"{self.root}/{key}", "rb") as fh:
                return fh.read()
        except (OSError, ValueError):
            return None

    def write(self, key: str, data: bytes) -> None:
        write_atomic(self.root / key, data)


class StoreFiles:
    """An artifact inside any zarr 3 store (`zarr.abc.store.Store`), under `prefix`."""

    def __init__(self, store: Any, prefix: str = ""):
        self.store = store
        self.prefix = prefix.strip("/")

    def _key(self, key: str) -> str:
        return f"{self.prefix}/{key}" if self.prefix else key

    def sizes(self) -> dict[str, int]:
        from zarr.core.sync import sync

        async def collect() -> dict[str, int]:
            out = {}
            lead = self.prefix + "/" if self.prefix else ""
            async for k in self.store.list_prefix(lead):
                out[k[len(lead):]] = await self.store.getsize(k)
            return out

        return sync(collect())

    def size(self, key: str) -> int | None:
        from zarr.core.sync import sync

        try:
            return sync(self.store.getsize(self._key(key)))
        except (FileNotFoundError, KeyError):
            return None

    def sizes_of(self, keys: Iterable[str]) -> dict[str, int | None]:
        have = self.sizes()  # one listing beats a request per object
        return {k: have.get(k) for k in keys}

    def read(self, key: str) -> bytes | None:
        from zarr.core.buffer import default_buffer_prototype
        from zarr.core.sync import sync

        buf = sync(self.store.get(self._key(key), prototype=default_buffer_prototype()))
        return None if buf is None else buf.to_bytes()

    def write(self, key: str, data: bytes) -> None:
        from zarr.core.buffer import default_buffer_prototype
        from zarr.core.sync import sync

        sync(self.store.set(self._key(key), default_buffer_prototype().buffer.from_bytes(data)))


def files_of(target: Any) -> ArtifactFiles:
    """A path (str / Path) is a local folder; anything else is taken for a zarr store."""
    if isinstance(target, (str, Path)):
        return LocalFiles(target)
    if hasattr(target, "sizes") and hasattr(target, "read"):
        return target
    return StoreFiles(target)


def checksum(data: bytes) -> int:
    return zlib.crc32(data) & 0xFFFFFFFF


# writing ---------------------------------------------------------------------------------------
def write_manifest(target: Any) -> dict:
    """Checksum every file of the artifact and write `manifest.json`; returns the manifest."""
    files = files_of(target)
    entries = {}
    for key in sorted(files.sizes()):
        if key == MANIFEST or key.rsplit("/", 1)[-1].startswith("."):
            continue
        data = files.read(key)
        if data is None:
            continue
        entries[key] = [len(data), checksum(data)]
    manifest = {"format": FORMAT, "version": VERSION, "hash": "crc32", "files": entries}
    files.write(MANIFEST, json.dumps(manifest, separators=(",", ":"), sort_keys=True).encode())
    return manifest


# checking --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Damage:
    """One damaged part of an artifact: the array (or `<root>`), and what is wrong."""

    array: str
    what: str

    def __str__(self) -> str:
        return f"{self.array} ({self.what})"


def describe(key: str) -> tuple[str, str]:
    """('values', 'chunk 3,0') for 'values/c/3/0'; ('values', 'metadata') for 'values/zarr.json'."""
    if key == METADATA:
        return "<root>", "attributes and metadata zarr.json"
    if key.endswith("/" + METADATA):
        return key[: -len(METADATA) - 1], "metadata zarr.json"
    if "/c/" in key:
        array, chunk = key.split("/c/", 1)
        return array, "chunk " + chunk.replace("/", ",")
    if key.endswith("/c"):
        return key[:-2], "chunk (scalar)"
    return key, "file"


def read_manifest(files: ArtifactFiles) -> tuple[dict | None, Damage | None]:
    raw = files.read(MANIFEST)
    if raw is None:
        return None, Damage("<artifact>", f"no {MANIFEST}: written before checksums, or damaged")
    try:
        manifest = json.loads(raw)
        entries = manifest["files"]
        if manifest.get("format") != FORMAT or not isinstance(entries, dict):
            raise ValueError("not a manifest")
        for v in entries.values():
            if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, int) for x in v)):
                raise ValueError("bad entry")
    except (ValueError, KeyError, TypeError, AttributeError):
        return None, Damage("<artifact>", f"{MANIFEST} does not parse")
    return manifest, None


def check(target: Any, deep: bool = False, first_only: bool = False) -> list[Damage]:
    """Every damage found in the artifact (empty when intact). Cheap unless `deep`."""
    files = files_of(target)
    manifest, bad = read_manifest(files)
    if bad:
        return [bad]
    damages: list[Damage] = []
    entries = manifest["files"]
    if METADATA not in entries:
        return [Damage("<root>", f"{MANIFEST} lists no root zarr.json")]
    present = files.sizes_of(entries)
    for key, (size, crc) in entries.items():
        have = present[key]
        array, part = describe(key)
        if have is None:
            damages.append(Damage(array, f"{part} missing"))
        elif have != size:
            damages.append(Damage(array, f"{part} {'truncated' if have < size else 'grown'}: "
                                         f"{have} of {size} bytes"))
        elif deep or key.endswith(METADATA):
            data = files.read(key)
            if data is None:
                damages.append(Damage(array, f"{part} unreadable"))
            elif deep and checksum(data) != crc:
                damages.append(Damage(array, f"{part} checksum mismatch"))
            elif key.endswith(METADATA):
                try:
                    json.loads(data)
                except ValueError:
                    damages.append(Damage(array, f"{part} does not parse"))
        if damages and first_only:
            break
    return damages


def summary(damages: Iterable[Damage], limit: int = 3) -> str:
    damages = list(damages)
    text = "; ".join(str(d) for d in damages[:limit])
    if len(damages) > limit:
        text += f"; and {len(damages) - limit} more"
    return text

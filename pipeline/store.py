"""The artifact store: `cache/<scene>/<stage>/<key>.zarr`, a `latest` pointer per stage.

An artifact is written into a temporary sibling (`.tmp-<key>-<pid>.zarr`) and renamed into place
only once every array and attribute is written, so a run killed at any moment leaves no artifact
under its final name; leftovers of dead writers are removed by the next run. Pointers are
replaced atomically (write + os.replace). The last thing written before the rename is the
checksum manifest (`pipeline.integrity`); chunks are zstd frames with their content checksum on,
so a flipped byte also fails to decompress when read.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
import warnings
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from . import atomic, integrity
from .stage import GROUND_TRUTH_ATTR, Array, ArtifactView, Outputs, Stream

LATEST = "latest"


def cache_root() -> Path | str:
    """The cache folder, or an object-store URL (`s3://bucket/prefix`, see pipeline/objstore.py)."""
    root = os.environ.get("ECONSG_CACHE") or ""
    return root.rstrip("/") if "://" in root else Path(root or Path.cwd() / "cache")


def outputs_root() -> Path:
    return Path(os.environ.get("ECONSG_OUTPUTS") or Path.cwd() / "outputs")


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None  # zarr attributes are JSON: NaN becomes null
    return value


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Store:
    def __init__(self, root: Path, scene: str, frame_dims: tuple[str, ...] = ()):
        self.root = Path(root)
        self.scene = scene
        self.scene_dir = self.root / scene
        self.frame_dims = tuple(frame_dims)  # leading dims stored one frame per chunk

    # paths -----------------------------------------------------------------------------------
    def stage_dir(self, stage: str) -> Path:
        return self.scene_dir / stage

    def artifact_path(self, stage: str, key: str) -> Path:
        return self.stage_dir(stage) / f"{key}.zarr"

    def exists(self, stage: str, key: str) -> bool:
        return (self.artifact_path(stage, key) / "zarr.json").exists()

    def present(self, stage: str, key: str) -> bool:
        """Something is under the artifact's final name (intact or not)."""
        return self.artifact_path(stage, key).is_dir()

    def check(self, stage: str, key: str, deep: bool = False) -> list[integrity.Damage]:
        """The damages of an artifact: cheap (sizes, metadata) or `deep` (every checksum)."""
        return integrity.check(self.artifact_path(stage, key), deep=deep, first_only=False)

    def move_aside(self, stage: str, key: str) -> Path:
        """Move a damaged artifact out of the cache's way (kept for inspection, never read)."""
        path = self.artifact_path(stage, key)
        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S")
        target = path.parent / f".damaged-{key}-{stamp}.zarr"
        n = 1
        while target.exists():
            n += 1
            target = path.parent / f".damaged-{key}-{stamp}-{n}.zarr"
        os.rename(path, target)
        return target

    # pointers --------------------------------------------------------------------------------
    def latest(self, stage: str, variant: str = "") -> str | None:
        p = self.stage_dir(stage) / (LATEST + (f".{variant}" if variant else ""))
        try:
            key = p.read_text().strip()
        except OSError:
            return None
        return key or None

    def set_latest(self, stage: str, key: str, variant: str = "") -> None:
        d = self.stage_dir(stage)
        d.mkdir(parents=True, exist_ok=True)
        p = d / (LATEST + (f".{variant}" if variant else ""))
        atomic.write_atomic(p, key + "\n")

    def pointers(self) -> dict[str, set[str]]:
        """Every key any pointer names, per stage."""
        named: dict[str, set[str]] = {}
        if not self.scene_dir.exists():
            return named
        for stage_dir in self.scene_dir.iterdir():
            if not stage_dir.is_dir():
                continue
            for p in stage_dir.glob(LATEST + "*"):
                if p.name.startswith("."):
                    continue
                key = p.read_text().strip()
                if key:
                    named.setdefault(stage_dir.name, set()).add(key)
        return named

    # reading ---------------------------------------------------------------------------------
    def open(self, stage: str, key: str) -> ArtifactView:
        import zarr

        path = self.artifact_path(stage, key)
        if not (path / "zarr.json").exists():
            raise FileNotFoundError(f"no artifact {stage}/{key} under {self.stage_dir(stage)}")
        group = zarr.open_group(str(path), mode="r")
        with warnings.catch_warnings():  # the checksum manifest is an object zarr does not know
            warnings.filterwarnings("ignore", message=f"Object at {integrity.MANIFEST}")
            arrays = {name: group[name] for name in group.array_keys()}
        return ArtifactView(stage, key, arrays, dict(group.attrs))

    def read_attrs(self, stage: str, key: str) -> dict:
        path = self.artifact_path(stage, key) / "zarr.json"
        meta = json.loads(path.read_text())
        return dict(meta.get("attributes", {}))

    # writing ---------------------------------------------------------------------------------
    def write(self, stage: str, key: str, outputs: Outputs, attrs: dict, progress: Any = None,
              replace: bool = False, finalize: Any = None) -> Path:
        """Write an artifact atomically.

        `progress(iterable, total, desc)` wraps streamed frames; `finalize()` returns attributes
        known only once the arrays are written (duration, peak memory). With `replace`, an
        existing artifact under the same key is swapped out (a forced rerun).
        """
        import zarr

        final = self.artifact_path(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.parent / f".tmp-{key}-{atomic.token()}.zarr"  # unique: threads of one process too
        try:
            group = zarr.open_group(str(tmp), mode="w")
            for name, spec in outputs.arrays.items():
                self._write_array(group, name, spec, progress)
            extra = finalize() if finalize else {}
            group.attrs.update(self._root_attrs(outputs, attrs, extra))
            integrity.write_manifest(tmp)
            if final.exists():
                if replace:
                    trash = final.parent / f".tmp-old-{key}-{atomic.token()}.zarr"
                    os.rename(final, trash)
                    os.rename(tmp, final)
                    shutil.rmtree(trash, ignore_errors=True)
                else:  # a concurrent identical run finished first: same key, same content
                    shutil.rmtree(tmp)
            else:
                os.rename(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return final

    @staticmethod
    def _root_attrs(outputs: Outputs, attrs: dict, extra: dict) -> dict:
        """The root attributes of an artifact (shared by every store backend)."""
        return _jsonable({**outputs.attrs, **attrs, **extra, GROUND_TRUTH_ATTR: outputs.ground_truth_names()})

    def _chunks(self, shape: tuple[int, ...], dims: tuple[str, ...], chunks: tuple[int, ...] | None):
        if chunks:
            return chunks
        if shape and dims and dims[0] in self.frame_dims and len(shape) > 1:
            return (1,) + tuple(max(1, s) for s in shape[1:])
        return "auto"

    def _write_array(self, group, name: str, spec: Array | Stream, progress) -> None:
        from zarr.codecs import ZstdCodec

        zstd = ZstdCodec(level=0, checksum=True)  # the default codec, with the frame checksum on
        if isinstance(spec, Stream):
            arr = group.create_array(name, shape=spec.shape, dtype=spec.dtype,
                                     chunks=self._chunks(spec.shape, spec.dims, None),
                                     dimension_names=spec.dims, fill_value=0, compressors=zstd)
            frames: Any = spec.frames
            if progress is not None:
                frames = progress(frames, total=spec.shape[0], desc=f"writing {name}")
            count = 0
            for i, frame in enumerate(frames):
                if i >= spec.shape[0]:
                    raise ValueError(f"stream {name!r} yielded more than {spec.shape[0]} frames")
                frame = np.asarray(frame)
                if frame.shape != spec.shape[1:]:
                    raise ValueError(f"stream {name!r} frame {i}: shape {frame.shape}, expected {spec.shape[1:]}")
                arr[i] = frame.astype(spec.dtype, copy=False)
                count += 1
            if count != spec.shape[0]:
                raise ValueError(f"stream {name!r} yielded {count} frames, expected {spec.shape[0]}")
            return
        data = spec.data
        if data.dtype.kind in "UOT":
            arr = group.create_array(name, shape=data.shape, dtype=str, dimension_names=spec.dims,
                                     compressors=zstd)
            if data.size:
                # numpy's variable-width StringDType (what zarr reads back) has no fixed-width cast
                arr[...] = np.asarray(data.astype(object) if data.dtype.kind == "T" else data, dtype=str)
            return
        arr = group.create_array(name, shape=data.shape, dtype=data.dtype,
                                 chunks=self._chunks(data.shape, spec.dims, spec.chunks),
                                 dimension_names=spec.dims, fill_value=0 if data.dtype != bool else False,
                                 compressors=zstd)
        if data.size:
            arr[...] = data

    # housekeeping ----------------------------------------------------------------------------
    def artifacts(self) -> Iterator[tuple[str, str, Path]]:
        if not self.scene_dir.exists():
            return
        for stage_dir in sorted(self.scene_dir.iterdir()):
            if not stage_dir.is_dir():
                continue
            for p in sorted(stage_dir.glob("*.zarr")):
                if not p.name.startswith("."):
                    yield stage_dir.name, p.name[:-5], p

    def clean_stale_temporaries(self) -> list[Path]:
        """Remove `.tmp-*` artifacts whose writer process is gone (a killed run)."""
        removed = []
        if not self.scene_dir.exists():
            return removed
        for tmp in self.scene_dir.glob("*/.tmp-*.zarr"):
            try:
                pid = atomic.pid_of(tmp.name[:-5].rsplit("-", 1)[1])
            except IndexError:
                pid = -1
            if pid != os.getpid() and not _pid_alive(pid):
                shutil.rmtree(tmp, ignore_errors=True)
                removed.append(tmp)
        return removed


def dir_size(path: Path) -> int:
    total = 0
    for root, _, files in os.walk(path):
        for f in files:
            try:
                total += os.path.getsize(os.path.join(root, f))
            except OSError:
                pass
    return total

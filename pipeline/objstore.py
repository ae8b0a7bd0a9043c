"""The cache on an object store: `ECONSG_CACHE=s3://bucket/prefix`, through zarr 3's ObjectStore.

Object stores have no rename, so an artifact is published in two steps:

    <prefix>/<scene>/<stage>/<key>.zarr/<upload>/...      the Zarr group, written by one writer
    <prefix>/<scene>/<stage>/<key>.zarr/commit.json       {"upload": <upload>}, a create-only put

`<upload>` is a fresh random id per write, so two writers of one key never write the same object.
The marker is put with `If-None-Match: *` (obstore's `mode="create"`): the first writer's put
wins, the second gets AlreadyExistsError, deletes its own upload and reuses the winner's. A reader
opens only the upload a marker names, so an upload that is still going on, or was killed between
its data and its marker, is never read; `status` calls it missing and the next run recomputes it.
`gc` removes uploads no marker names once they are older than a grace period (they may be a
writer's in progress). A forced rerun overwrites the marker (an ordinary put: one object, atomic).

Endpoint and credentials come from the standard AWS environment variables (AWS_ENDPOINT_URL,
AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_SESSION_TOKEN, AWS_DEFAULT_REGION), read by obstore;
this module never reads the secret values except to blank them out of error messages.

obstore is imported inside the functions that use it: a local-disk run never loads it.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any, Iterator
from urllib.parse import urlsplit

from .stage import ArtifactView, Outputs
from .store import LATEST, Store, _jsonable

COMMIT = "commit.json"
SECRET_VARS = ("AWS_SECRET_ACCESS_KEY", "AWS_ACCESS_KEY_ID", "AWS_SESSION_TOKEN")
UPLOAD_GRACE_S = 3600.0  # gc leaves uncommitted uploads younger than this (a writer may be at work)


class CacheError(Exception):
    """The cache location cannot be used (bad URL, unreachable endpoint, missing bucket, refused)."""


def is_remote(root: Any) -> bool:
    return isinstance(root, str) and "://" in root


def redact(text: str) -> str:
    """`text` with the values of the AWS credential variables blanked out."""
    for var in SECRET_VARS:
        value = os.environ.get(var)
        if value and len(value) >= 4:
            text = text.replace(value, "***")
    return text


def _first_line(exc: BaseException) -> str:
    msg = str(exc).strip().splitlines()
    return redact(msg[0] if msg else type(exc).__name__)


def parse_url(url: str) -> tuple[str, str]:
    """(bucket, prefix) of `s3://bucket/prefix`; a CacheError for anything else."""
    parts = urlsplit(url)
    if parts.scheme != "s3":
        raise CacheError(f"ECONSG_CACHE={url}: only s3:// object-store URLs are supported (or a folder)")
    if "@" in parts.netloc or parts.password or parts.username:
        raise CacheError("ECONSG_CACHE: credentials in the cache URL are refused; "
                         "set AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY instead")
    if not parts.netloc:
        raise CacheError(f"ECONSG_CACHE={url}: no bucket (expected s3://bucket/prefix)")
    return parts.netloc, parts.path.strip("/")


def _s3(bucket: str, prefix: str, quick: bool = False):
    """An obstore S3Store; configuration from the AWS environment variables."""
    from datetime import timedelta

    from obstore.store import S3Store

    client: dict[str, Any] = {}
    endpoint = os.environ.get("AWS_ENDPOINT_URL") or os.environ.get("AWS_ENDPOINT_URL_S3") or ""
    if endpoint.startswith("http://"):
        client["allow_http"] = True
    kwargs: dict[str, Any] = {}
    if quick:  # the pre-flight check: fail in seconds, not after minutes of back-off
        client.update(connect_timeout="5s", timeout="10s")
        kwargs["retry_config"] = {"max_retries": 1, "retry_timeout": timedelta(seconds=8),
                                  "backoff": {"init_backoff": timedelta(milliseconds=100),
                                              "max_backoff": timedelta(seconds=1), "base": 2}}
    return S3Store(bucket, prefix=prefix or None, client_options=client, **kwargs)


def _join(*parts: str) -> str:
    return "/".join(p.strip("/") for p in parts if p and p.strip("/"))


def check(url: str) -> None:
    """Reach the bucket once (a one-object listing); a CacheError naming the URL if that fails."""
    bucket, prefix = parse_url(url)
    import obstore

    try:
        store = _s3(bucket, prefix, quick=True)
        obstore.list_with_delimiter(store, None)
    except CacheError:
        raise
    except Exception as exc:  # obstore's errors carry the HTTP status; never the credentials
        text = _first_line(exc)
        low = str(exc).lower()
        if "nosuchbucket" in low or "bucket does not exist" in low or "specified bucket" in low:
            why = "the bucket does not exist"
        elif any(s in low for s in ("403", "forbidden", "accessdenied", "invalidaccesskeyid",
                                    "signaturedoesnotmatch", "unauthenticated", "credential")):
            why = "access refused (check AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY)"
        elif any(s in low for s in ("connect", "dns", "timed out", "timeout", "refused")):
            why = "the endpoint cannot be reached" + (
                f" ({os.environ['AWS_ENDPOINT_URL']})" if os.environ.get("AWS_ENDPOINT_URL") else "")
        else:
            why = text
        raise CacheError(f"cache {url}: {why} [{type(exc).__name__}: {text[:200]}]") from None


def local_state_dir(root: Any) -> Path:
    """Where this machine keeps its own state for a cache root: the folder itself, or, for an
    object store, a folder in the temp dir named after the URL (scene locks, file fingerprints)."""
    if not is_remote(root):
        return Path(root)
    digest = hashlib.sha256(str(root).encode()).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / "econsg-s3" / digest


def open_store(root: Any, scene: str, frame_dims: tuple[str, ...] = ()) -> Store:
    if is_remote(root):
        return ObjectCacheStore(root, scene, frame_dims)
    return Store(Path(root), scene, frame_dims)


def list_scenes(root: Any) -> list[str]:
    if not is_remote(root):
        root = Path(root)
        return sorted(p.name for p in root.iterdir() if p.is_dir()) if root.exists() else []
    import obstore

    bucket, prefix = parse_url(root)
    listing = obstore.list_with_delimiter(_s3(bucket, prefix), None)
    return sorted(p.rstrip("/").rsplit("/", 1)[-1] for p in listing["common_prefixes"])


class _UploadFiles:
    """One upload's objects for pipeline/integrity.py: sizes from one listing (not a HEAD per
    object, as through zarr's store API), reads and writes through obstore."""

    def __init__(self, base, prefix: str):
        self.base, self.prefix = base, prefix.strip("/")

    def sizes(self) -> dict[str, int]:
        import obstore

        lead = self.prefix + "/"
        return {o["path"][len(lead):]: int(o["size"]) for batch in obstore.list(self.base, lead) for o in batch}

    def size(self, key: str) -> int | None:
        return self.sizes().get(key)

    def sizes_of(self, keys) -> dict[str, int | None]:
        have = self.sizes()
        return {k: have.get(k) for k in keys}

    def read(self, key: str) -> bytes | None:
        import obstore
        from obstore.exceptions import NotFoundError

        try:
            return bytes(obstore.get(self.base, _join(self.prefix, key)).bytes())
        except (NotFoundError, FileNotFoundError):
            return None

    def write(self, key: str, data: bytes) -> None:
        import obstore

        obstore.put(self.base, _join(self.prefix, key), data)


class _Aside(str):
    """Where a damaged artifact was set aside; `.name` as for a Path."""

    @property
    def name(self) -> str:
        return self.rsplit("/", 1)[-1]


class ObjectCacheStore(Store):
    """`Store` on `s3://bucket/prefix`: same methods, publish by create-only marker."""

    def __init__(self, url: str, scene: str, frame_dims: tuple[str, ...] = ()):
        self.url = url.rstrip("/")
        self.frame_dims = tuple(frame_dims)
        self.bucket, self.prefix = parse_url(self.url)
        self.scene = scene
        self.root = self.url
        # the scene lock is a local file: it serialises runs on this machine, as on a folder;
        # between machines the create-only marker keeps writers apart
        self.scene_dir = local_state_dir(self.url) / scene
        self._base = None
        self._commits: dict[tuple[str, str], str] = {}

    def __getstate__(self) -> dict:
        return {"url": self.url, "scene": self.scene, "frame_dims": self.frame_dims}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["url"], state["scene"], state["frame_dims"])

    @property
    def base(self):
        if self._base is None:
            self._base = _s3(self.bucket, self.prefix)
        return self._base

    # paths -----------------------------------------------------------------------------------
    def _stage(self, stage: str) -> str:
        return _join(self.scene, stage)

    def _artifact(self, stage: str, key: str) -> str:
        return _join(self.scene, stage, f"{key}.zarr")

    def artifact_path(self, stage: str, key: str) -> str:  # type: ignore[override]
        return f"{self.url}/{self._artifact(stage, key)}"

    def stage_dir(self, stage: str) -> str:  # type: ignore[override]
        return f"{self.url}/{self._stage(stage)}"

    def _upload_of(self, stage: str, key: str) -> str | None:
        import obstore
        from obstore.exceptions import NotFoundError

        hit = self._commits.get((stage, key))
        if hit:
            return hit
        try:
            raw = bytes(obstore.get(self.base, _join(self._artifact(stage, key), COMMIT)).bytes())
        except (NotFoundError, FileNotFoundError):
            return None
        upload = json.loads(raw)["upload"]
        self._commits[(stage, key)] = upload
        return upload

    def _zarr(self, stage: str, key: str, upload: str, read_only: bool):
        from zarr.storage import ObjectStore

        prefix = _join(self.prefix, self._artifact(stage, key), upload)
        return ObjectStore(_s3(self.bucket, prefix), read_only=read_only)

    def exists(self, stage: str, key: str) -> bool:
        return self._upload_of(stage, key) is not None

    def present(self, stage: str, key: str) -> bool:
        """Committed (intact or not): an uncommitted upload is not there at all."""
        return self.exists(stage, key)

    def check(self, stage: str, key: str, deep: bool = False) -> list:
        """The damages of the committed upload (pipeline/integrity.py over the zarr store)."""
        from . import integrity

        upload = self._upload_of(stage, key)
        if upload is None:
            return [integrity.Damage("<artifact>", "not committed")]
        # an upload is immutable (a rewrite gets a new id): once it passed the cheap check on this
        # machine, that is remembered; `verify` (deep) always reads everything
        memo = self.scene_dir / ".checked" / stage / f"{key}-{upload}"
        if not deep and memo.exists():
            return []
        files = _UploadFiles(self.base, _join(self._artifact(stage, key), upload))
        damages = integrity.check(files, deep=deep, first_only=False)
        if not damages:
            memo.parent.mkdir(parents=True, exist_ok=True)
            memo.touch()
        return damages

    def move_aside(self, stage: str, key: str) -> "_Aside":
        """Set a damaged artifact aside: its marker is kept as `damaged-<time>.json` and removed,
        so the upload is no longer read (gc deletes it past the grace period)."""
        import obstore

        upload = self._upload_of(stage, key)
        stamp = time.strftime("%Y%m%dT%H%M%S")
        name = f"damaged-{stamp}-{uuid.uuid4().hex[:6]}.json"
        base = self._artifact(stage, key)
        obstore.put(self.base, _join(base, name), json.dumps({"upload": upload}).encode())
        obstore.delete(self.base, _join(base, COMMIT))
        self._commits.pop((stage, key), None)
        return _Aside(f"{self.artifact_path(stage, key)}/{upload}")

    # pointers --------------------------------------------------------------------------------
    def _pointer(self, stage: str, variant: str) -> str:
        return _join(self._stage(stage), LATEST + (f".{variant}" if variant else ""))

    def latest(self, stage: str, variant: str = "") -> str | None:
        import obstore
        from obstore.exceptions import NotFoundError

        try:
            key = bytes(obstore.get(self.base, self._pointer(stage, variant)).bytes()).decode().strip()
        except (NotFoundError, FileNotFoundError):
            return None
        return key or None

    def set_latest(self, stage: str, key: str, variant: str = "") -> None:
        import obstore

        if self.latest(stage, variant) != key:
            obstore.put(self.base, self._pointer(stage, variant), (key + "\n").encode())

    def _listing(self, prefix: str) -> dict:
        import obstore

        return obstore.list_with_delimiter(self.base, prefix.rstrip("/") + "/")

    def pointers(self) -> dict[str, set[str]]:
        import obstore

        named: dict[str, set[str]] = {}
        for stage in self._stages():
            for obj in self._listing(self._stage(stage))["objects"]:
                name = obj["path"].rsplit("/", 1)[-1]
                if name.startswith(LATEST):
                    key = bytes(obstore.get(self.base, obj["path"]).bytes()).decode().strip()
                    if key:
                        named.setdefault(stage, set()).add(key)
        return named

    def _stages(self) -> list[str]:
        return sorted(p.rstrip("/").rsplit("/", 1)[-1] for p in self._listing(self.scene)["common_prefixes"])

    # reading ---------------------------------------------------------------------------------
    def open(self, stage: str, key: str) -> ArtifactView:
        import warnings

        import zarr

        from . import integrity

        upload = self._upload_of(stage, key)
        if upload is None:
            raise FileNotFoundError(f"no artifact {stage}/{key} under {self.stage_dir(stage)}")
        group = zarr.open_group(self._zarr(stage, key, upload, read_only=True), mode="r")
        with warnings.catch_warnings():  # the checksum manifest is an object zarr does not know
            warnings.filterwarnings("ignore", message=f"Object at {integrity.MANIFEST}")
            arrays = {name: group[name] for name in group.array_keys()}
        return ArtifactView(stage, key, arrays, dict(group.attrs))

    def read_attrs(self, stage: str, key: str) -> dict:
        import obstore

        upload = self._upload_of(stage, key)
        if upload is None:
            raise FileNotFoundError(f"no artifact {stage}/{key} under {self.stage_dir(stage)}")
        meta = json.loads(bytes(obstore.get(self.base, _join(self._artifact(stage, key), upload, "zarr.json")).bytes()))
        return dict(meta.get("attributes", {}))

    # writing ---------------------------------------------------------------------------------
    def write(self, stage: str, key: str, outputs: Outputs, attrs: dict, progress: Any = None,
              replace: bool = False, finalize: Any = None) -> str:  # type: ignore[override]
        """Upload under a fresh id, then commit the marker (create-only unless `replace`)."""
        import obstore
        import zarr
        from obstore.exceptions import AlreadyExistsError

        from . import integrity

        upload = f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:12]}"
        try:
            zstore = self._zarr(stage, key, upload, read_only=False)
            group = zarr.open_group(zstore, mode="w")
            for name, spec in outputs.arrays.items():
                self._write_array(group, name, spec, progress)
            extra = finalize() if finalize else {}
            group.update_attributes(self._root_attrs(outputs, attrs, extra))  # one PUT
            integrity.write_manifest(_UploadFiles(self.base, _join(self._artifact(stage, key), upload)))  # last before the marker
            marker = json.dumps({"upload": upload, "stage": stage, "key": key}).encode()
            self._commit(stage, key, marker, replace)
        except AlreadyExistsError:  # another writer of the same key committed first: reuse theirs
            self._delete_prefix(_join(self._artifact(stage, key), upload))
            self._commits.pop((stage, key), None)
            return self.artifact_path(stage, key)
        except BaseException:
            try:
                self._delete_prefix(_join(self._artifact(stage, key), upload))
            except Exception:  # the upload stays invisible without its marker; gc removes it
                pass
            raise
        self._commits[(stage, key)] = upload
        return self.artifact_path(stage, key)

    def _commit(self, stage: str, key: str, marker: bytes, replace: bool) -> None:
        import obstore

        obstore.put(self.base, _join(self._artifact(stage, key), COMMIT), marker,
                    mode="overwrite" if replace else "create")

    def _delete_prefix(self, prefix: str) -> int:
        import obstore

        paths = [o["path"] for batch in obstore.list(self.base, prefix.rstrip("/") + "/") for o in batch]
        if paths:
            obstore.delete(self.base, paths)
        return len(paths)

    # housekeeping ----------------------------------------------------------------------------
    def artifacts(self) -> Iterator[tuple[str, str, str]]:  # type: ignore[override]
        for stage in self._stages():
            for p in self._listing(self._stage(stage))["common_prefixes"]:
                name = p.rstrip("/").rsplit("/", 1)[-1]
                if name.endswith(".zarr"):
                    yield stage, name[:-5], self.artifact_path(stage, name[:-5])

    def uploads(self, stage: str, key: str) -> dict[str, tuple[int, float]]:
        """Every upload under the key: id -> (bytes, newest modification as a unix time)."""
        import obstore

        out: dict[str, tuple[int, float]] = {}
        base = self._artifact(stage, key) + "/"
        for batch in obstore.list(self.base, base):
            for o in batch:
                rest = o["path"][len(base):]  # paths are relative to the prefix
                if "/" not in rest:
                    continue  # commit.json, damaged-*.json: markers, not uploads
                upload = rest.split("/", 1)[0]
                size, newest = out.get(upload, (0, 0.0))
                out[upload] = (size + int(o["size"]), max(newest, o["last_modified"].timestamp()))
        return out

    def size(self, stage: str, key: str) -> int:
        upload = self._upload_of(stage, key)
        return self.uploads(stage, key).get(upload, (0, 0.0))[0] if upload else 0

    def remove(self, stage: str, key: str) -> None:
        """Marker first (the artifact vanishes at once), then its data."""
        import obstore

        try:
            obstore.delete(self.base, _join(self._artifact(stage, key), COMMIT))
        except FileNotFoundError:
            pass
        self._commits.pop((stage, key), None)
        self._delete_prefix(self._artifact(stage, key))

    def orphan_uploads(self, stage: str, key: str, grace_s: float = UPLOAD_GRACE_S) -> list[tuple[str, int]]:
        """Uploads under the key that no marker names and that nobody touched for `grace_s`."""
        self._commits.pop((stage, key), None)
        committed = self._upload_of(stage, key)
        now = time.time()
        return [(u, size) for u, (size, newest) in self.uploads(stage, key).items()
                if u != committed and now - newest >= grace_s]

    def remove_upload(self, stage: str, key: str, upload: str) -> None:
        self._delete_prefix(_join(self._artifact(stage, key), upload))

    def clean_stale_temporaries(self) -> list:
        return []  # uploads without a marker are invisible; `gc` removes them past the grace period


def push_artifact(local: Store, remote: ObjectCacheStore, stage: str, key: str) -> bool:
    """Copy one artifact of a folder cache into an object-store cache, published like any write
    (its files under a fresh upload, then the create-only marker). False if the key was there."""
    import obstore

    if remote.exists(stage, key):
        return False
    src = Path(local.artifact_path(stage, key))
    upload = f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:12]}"
    base = _join(remote._artifact(stage, key), upload)
    for path in sorted(src.rglob("*")):
        if path.is_file():
            obstore.put(remote.base, _join(base, path.relative_to(src).as_posix()), path.read_bytes())
    from obstore.exceptions import AlreadyExistsError

    try:
        remote._commit(stage, key, json.dumps({"upload": upload, "stage": stage, "key": key}).encode(), False)
    except AlreadyExistsError:
        remote.remove_upload(stage, key, upload)
        return False
    return True

"""Content-addressed artifact store: ``<root>/<stage>/<key>/`` folders with a manifest.

An artifact is written into ``<root>/<stage>/.tmp/<key>-<random>/`` and renamed to its key only once
every file and the manifest are on disk, so a reader never sees half an artifact. A per-key lock file
serialises two processes that compute the same key: the second one waits and reuses the first one's
result. A hit is trusted only if the folder is whole (manifest present, every listed file there with its
recorded size); a damaged folder is moved aside with a warning and recomputed.

The manifest (``manifest.json``) is the system of record for lineage::

    {"schema": 1, "stage": "clips", "key": "…", "parents": {"dataset": "…", "split": "…"},
     "config": {...resolved sections...}, "code_version": "…", "code_modules": [...],
     "files": {"val.parquet": {"size": 123, "sha256": "…"}, ...}, "created": "2026-…Z",
     "seconds": 1.2, "summary": {...}, "environment": {...}}
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import logging
import os
import shutil
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from kept_lib.stage_api import ArtifactView

log = logging.getLogger("kept.store")

MANIFEST = "manifest.json"
MANIFEST_SCHEMA = 1
STORE_ENV = "KEPT_ARTIFACTS"
_HASH_CHUNK = 1 << 20


class StoreError(RuntimeError):
    """The store cannot be used (read-only, full disk, a manifest pointing outside its folder...)."""


class ArtifactRef(BaseModel):
    """The small reference a Prefect task returns (persisted as JSON, never the data itself)."""

    stage: str
    key: str
    status: str = "computed"  # computed | reused | forced | repaired

    @property
    def short(self) -> str:
        return f"{self.stage}/{self.key[:12]}"


def default_root() -> Path:
    """``$KEPT_ARTIFACTS`` if set, else ``./artifacts``."""
    return Path(os.environ.get(STORE_ENV) or "artifacts").expanduser().resolve()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(_HASH_CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def canonical_json(obj: Any) -> str:
    """Stable JSON used for hashing: sorted keys, no whitespace, non-JSON values as str."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def digest(obj: Any, length: int = 64) -> str:
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()[:length]


def artifact_key(stage: str, code_version: str, config: dict[str, Any], parents: dict[str, str]) -> str:
    """key = hash(stage name, stage code version, resolved stage config, parent keys)."""
    return digest({"stage": stage, "code": code_version, "config": config, "parents": parents}, 32)


def _utcnow() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _environment() -> dict[str, str]:
    from importlib import metadata

    import platform

    # the machine too: results quoted from an artifact (`kept results`) name where they were measured
    env = {"python": ".".join(map(str, __import__("sys").version_info[:3])), "platform": platform.platform(),
           "machine": platform.machine(), "cpu_count": str(os.cpu_count())}
    for dist in ("torch", "transformers", "peft", "timm", "hnswlib", "nuscenes-devkit", "prefect", "numpy"):
        try:
            env[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return env


def _safe_relpath(base: Path, relative: str) -> Path:
    """Resolve ``relative`` under ``base``; refuse anything that escapes it (path traversal)."""
    if os.path.isabs(relative) or "\x00" in relative:
        raise StoreError(f"manifest of {base} lists an absolute or invalid path {relative!r}")
    p = (base / relative).resolve()
    b = base.resolve()
    if p != b and b not in p.parents:
        raise StoreError(f"manifest of {base} lists {relative!r}, which points outside the artifact")
    return p


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON to ``path`` through a temporary file and an atomic rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=2, sort_keys=True, default=str)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


@dataclass(frozen=True)
class Damage:
    reason: str


def configured_root(cfg: Any) -> str | None:
    """The ``store.root`` a pipeline config sets, or None (configs without a store section included)."""
    return getattr(getattr(cfg, "store", None), "root", None) or None


class ArtifactStore:
    """A folder of content-addressed artifacts.

    Args:
        root: the store's root folder (created on first write).
    """

    def __init__(self, root: Path | str | None = None):
        self.root = Path(root).expanduser().resolve() if root else default_root()

    @classmethod
    def for_config(cls, cfg: Any) -> ArtifactStore:
        """The store a pipeline config names (``store.root``), else the default root."""
        return cls(configured_root(cfg))

    # ------------------------------------------------------------------ paths
    def path_for(self, stage: str, key: str) -> Path:
        if not stage or "/" in stage or stage.startswith(".") or not key or "/" in key or key.startswith("."):
            raise StoreError(f"invalid artifact address {stage!r}/{key!r}")
        return self.root / stage / key

    def checkpoint_dir(self, stage: str, key: str) -> Path:
        return self.root / "_checkpoints" / stage / key

    # ------------------------------------------------------------------ reading
    def read_manifest(self, stage: str, key: str) -> dict[str, Any] | None:
        p = self.path_for(stage, key) / MANIFEST
        if not p.is_file():
            return None
        try:
            with open(p, encoding="utf-8") as f:
                return json.load(f)
        except (OSError, json.JSONDecodeError):
            return None

    def check(self, stage: str, key: str, deep: bool = False) -> Damage | None:
        """Return why the artifact is not whole, or None if it is (``deep`` also re-hashes every file)."""
        folder = self.path_for(stage, key)
        if not folder.is_dir():
            return Damage("missing")
        m = self.read_manifest(stage, key)
        if m is None:
            return Damage(f"{folder / MANIFEST} is missing or not valid JSON")
        if m.get("stage") != stage or m.get("key") != key:
            return Damage(f"{folder / MANIFEST} names {m.get('stage')}/{m.get('key')}, not {stage}/{key}")
        for rel, info in m.get("files", {}).items():
            try:
                p = _safe_relpath(folder, rel)
            except StoreError as e:
                return Damage(str(e))
            if not p.is_file():
                return Damage(f"file {rel} is missing")
            if p.stat().st_size != info.get("size"):
                return Damage(f"file {rel} has {p.stat().st_size} bytes, manifest says {info.get('size')}")
            if deep and sha256_file(p) != info.get("sha256"):
                return Damage(f"file {rel} does not match its sha256")
        return None

    def get(self, stage: str, key: str) -> ArtifactView | None:
        """The artifact if it exists and is whole; a damaged one is moved aside (with a warning) → None."""
        damage = self.check(stage, key)
        if damage is None:
            return self.view(stage, key)
        if damage.reason != "missing":
            self._quarantine(stage, key, damage.reason)
        return None

    def view(self, stage: str, key: str) -> ArtifactView:
        m = self.read_manifest(stage, key)
        if m is None:
            raise StoreError(f"no artifact {stage}/{key} in {self.root}")
        return ArtifactView(stage=stage, key=key, path=self.path_for(stage, key), manifest=m)

    def _quarantine(self, stage: str, key: str, reason: str) -> None:
        folder = self.path_for(stage, key)
        dest = self.root / stage / ".damaged" / f"{key}-{int(time.time())}-{uuid.uuid4().hex[:6]}"
        log.warning("artifact %s/%s is damaged (%s); moving it to %s and recomputing", stage, key, reason, dest)
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.rename(folder, dest)
        except FileNotFoundError:
            pass  # another process already moved it

    def iter_manifests(self) -> Iterator[dict[str, Any]]:
        if not self.root.is_dir():
            return
        for stage_dir in sorted(self.root.iterdir()):
            if not stage_dir.is_dir() or stage_dir.name.startswith(("_", ".")):
                continue
            for art in sorted(stage_dir.iterdir()):
                if art.name.startswith(".") or not art.is_dir():
                    continue
                m = self.read_manifest(stage_dir.name, art.name)
                if m is not None:
                    yield m

    def resolve(self, address: str) -> ArtifactView:
        """Find an artifact by ``stage/key``, ``stage/key-prefix`` or a bare key prefix."""
        stage, _, key = address.strip("/").rpartition("/")
        matches = [
            m
            for m in self.iter_manifests()
            if m["key"].startswith(key) and (not stage or m["stage"] == stage)
        ]
        if not matches:
            raise StoreError(f"no artifact matches {address!r} in {self.root}")
        if len(matches) > 1:
            names = ", ".join(f"{m['stage']}/{m['key'][:12]}" for m in matches[:5])
            raise StoreError(f"{address!r} is ambiguous: {names}")
        return self.view(matches[0]["stage"], matches[0]["key"])

    # ------------------------------------------------------------------ writing
    @contextlib.contextmanager
    def _lock(self, stage: str, key: str) -> Iterator[None]:
        lock_dir = self.root / stage / ".locks"
        try:
            lock_dir.mkdir(parents=True, exist_ok=True)
            fd = os.open(lock_dir / f"{key}.lock", os.O_CREAT | os.O_RDWR, 0o644)
        except OSError as e:
            raise _store_write_error(self.root, e) from e
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)  # blocks while another process computes this key
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def compute(
        self,
        stage: str,
        key: str,
        build: Callable[[Path, Path], dict[str, Any]],
        manifest_fields: dict[str, Any],
        force: bool = False,
    ) -> tuple[ArtifactView, str]:
        """Return the artifact for (stage, key), building it if needed.

        Args:
            stage: stage name.
            key: the artifact key (see ``artifact_key``).
            build: ``build(out_dir, checkpoint_dir) -> summary``; writes the artifact's files into out_dir.
            manifest_fields: parents, config, code_version, ... recorded in the manifest.
            force: rebuild even if a whole artifact exists (it is replaced atomically).

        Returns:
            (view, status) with status ``"reused"``, ``"computed"``, ``"forced"`` or ``"repaired"``.
        """
        if not force and self.check(stage, key) is None:
            return self.view(stage, key), "reused"  # no lock needed to read: a read-only store still serves hits
        with self._lock(stage, key):
            damage = self.check(stage, key)
            if damage is None and not force:
                return self.view(stage, key), "reused"
            status = "forced" if damage is None else ("computed" if damage.reason == "missing" else "repaired")
            self._remove_stale_tmp(stage, key)
            if damage is not None and damage.reason != "missing":
                self._quarantine(stage, key, damage.reason)
            tmp = self.root / stage / ".tmp" / f"{key}-{uuid.uuid4().hex[:8]}"
            ckpt = self.checkpoint_dir(stage, key)
            try:
                tmp.mkdir(parents=True)
                ckpt.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise _store_write_error(self.root, e) from e
            started = time.perf_counter()
            try:
                summary = build(tmp, ckpt)
                files = self._hash_files(tmp)
                manifest = {
                    "schema": MANIFEST_SCHEMA,
                    "stage": stage,
                    "key": key,
                    **manifest_fields,
                    "files": files,
                    "created": _utcnow(),
                    "seconds": round(time.perf_counter() - started, 3),
                    "summary": summary or {},
                    "environment": _environment(),
                }
                write_json_atomic(tmp / MANIFEST, manifest)
                self._commit(tmp, self.path_for(stage, key), replace=(status == "forced"))
            except BaseException as exc:
                shutil.rmtree(tmp, ignore_errors=True)
                if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EDQUOT):
                    raise _store_write_error(self.root, exc) from exc
                raise
            shutil.rmtree(ckpt, ignore_errors=True)  # resumable state is no longer needed
            return self.view(stage, key), status

    def _remove_stale_tmp(self, stage: str, key: str) -> None:
        """Drop half-written folders of this key left by a killed process (we hold the key's lock)."""
        tmp_root = self.root / stage / ".tmp"
        if tmp_root.is_dir():
            for stale in tmp_root.glob(f"{key}-*"):
                log.warning("removing %s, left half-written by an interrupted run", stale)
                shutil.rmtree(stale, ignore_errors=True)

    @staticmethod
    def _hash_files(folder: Path) -> dict[str, dict[str, Any]]:
        files = {}
        for p in sorted(folder.rglob("*")):
            if p.is_file() and p.name != MANIFEST:
                rel = p.relative_to(folder).as_posix()
                files[rel] = {"size": p.stat().st_size, "sha256": sha256_file(p)}
        return files

    def _commit(self, tmp: Path, final: Path, replace: bool) -> None:
        if replace and final.exists():
            trash = final.parent / ".tmp" / f"{final.name}-old-{uuid.uuid4().hex[:8]}"
            os.rename(final, trash)
            os.rename(tmp, final)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            try:
                os.rename(tmp, final)
            except OSError as e:
                if e.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                    raise
                # Someone committed the same key without our lock (e.g. a filesystem without flock): keep
                # theirs if whole; our copy is identical by construction of the key.
                if self.check(final.parent.name, final.name) is not None:
                    raise
                shutil.rmtree(tmp, ignore_errors=True)
        _fsync_dir(final.parent)

    def delete(self, stage: str, key: str) -> None:
        folder = self.path_for(stage, key)
        if folder.exists():
            trash = folder.parent / ".tmp" / f"{key}-deleted-{uuid.uuid4().hex[:8]}"
            os.rename(folder, trash)
            shutil.rmtree(trash, ignore_errors=True)


def _store_write_error(root: Path, e: OSError) -> StoreError:
    if e.errno == errno.ENOSPC or e.errno == errno.EDQUOT:
        return StoreError(f"the artifact store {root} is full ({e.strerror}); free space or set KEPT_ARTIFACTS")
    if e.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        return StoreError(
            f"the artifact store {root} is not writable ({e.strerror}: {e.filename}); "
            "point KEPT_ARTIFACTS or store.root at a writable folder"
        )
    return StoreError(f"cannot write to the artifact store {root}: {e}")

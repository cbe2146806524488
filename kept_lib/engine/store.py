"""Content-addressed artifact store: ``<root>/<stage>/<key>/`` folders with a manifest.

An artifact is written into ``<root>/<stage>/.tmp/<key>-<random>/`` and renamed to its key only once
every file and the manifest are on disk, so a reader never sees half an artifact. A per-key lock file
serialises two processes that compute the same key: the second one waits and reuses the first one's
result. A hit is trusted only if the folder is whole (manifest present, every listed file there with its
recorded size and sha256, the hash checked through a per-user stat-keyed cache, ``kept_lib.engine.hashcache``);
a damaged folder is moved aside with a warning and recomputed. A manifest is trusted only if it is a JSON
object that names its own folder's stage and key; ``verify`` additionally checks that its parents exist and
that its key is the hash of what it claims (stage, code version, config, parents).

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
import fnmatch
import hashlib
import json
import logging
import os
import shutil
import signal
import socket
import stat
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from kept_lib.engine.hashcache import folder_signature, sha256_file, shared_cache, stamp_of
from kept_lib.engine.context import ArtifactView, StageInputError
from kept_lib.engine.signing import SIGNATURE, sign, signature_problem

log = logging.getLogger("kept.store")

MANIFEST = "manifest.json"
MANIFEST_SCHEMA = 1
STORE_ENV = "KEPT_ARTIFACTS"
LOCK_POLL_S = 0.2  # how often a process waiting for another one's key lock looks again


class StoreError(RuntimeError):
    """The store cannot be used (read-only, full disk, a manifest pointing outside its folder...)."""


class StageContractError(RuntimeError):
    """A build did not write a file its stage declares (``@stage(outputs=...)``): a bug, not bad input."""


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


def _environment() -> dict[str, Any]:
    from importlib import metadata

    import platform

    from kept_lib.engine.numerics import numeric_environment

    # the machine too: results quoted from an artifact (`kept results`) name where they were measured
    env = {"python": ".".join(map(str, __import__("sys").version_info[:3])), "platform": platform.platform(),
           "machine": platform.machine(), "cpu_count": str(os.cpu_count())}
    for dist in ("torch", "transformers", "peft", "timm", "hnswlib", "nuscenes-devkit", "prefect", "numpy"):
        try:
            env[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    # what the floats depend on (mode, CPU, kernel level, threads, MKL / oneDNN / BLAS builds, GPU): two
    # artifacts of one key agree to the last digit only where these agree (docs/reproducibility.md)
    env["numerics"] = numeric_environment()
    return env


def _safe_relpath(base: Path, relative: str, resolved_base: Path | None = None) -> Path:
    """Resolve ``relative`` under ``base``; refuse anything that escapes it (path traversal).
    ``resolved_base``: ``base.resolve()`` if the caller already has it (a check of many files)."""
    if os.path.isabs(relative) or "\x00" in relative:
        raise StoreError(f"manifest of {base} lists an absolute or invalid path {relative!r}")
    p = (base / relative).resolve()
    b = resolved_base or base.resolve()
    if p != b and b not in p.parents:
        raise StoreError(f"manifest of {base} lists {relative!r}, which points outside the artifact")
    return p


def _file_stat(base: Path, resolved_base: Path, relative: str, resolved_dirs: dict[str, bool]) -> os.stat_result | None:
    """``_safe_relpath`` + stat for a check of many files, without resolving every path: the relative path
    is refused lexically (absolute, NUL, ``..``), each directory it lies in is resolved once
    (``resolved_dirs`` caches that), and the file itself is ``lstat``-ed; only a symlinked file takes the
    slow path. Returns the file's stat, or None if it is not a regular file there."""
    if os.path.isabs(relative) or "\x00" in relative:
        raise StoreError(f"manifest of {base} lists an absolute or invalid path {relative!r}")
    if ".." in relative.split("/"):
        raise StoreError(f"manifest of {base} lists {relative!r}, which points outside the artifact")
    parent = os.path.dirname(relative)
    inside = resolved_dirs.get(parent)
    if inside is None:
        d = (base / parent).resolve()
        inside = resolved_dirs[parent] = d == resolved_base or resolved_base in d.parents
    if not inside:
        raise StoreError(f"manifest of {base} lists {relative!r}, which points outside the artifact")
    try:
        st = os.lstat(os.path.join(resolved_base, relative))
    except OSError:
        return None
    if stat.S_ISLNK(st.st_mode):  # a link may point anywhere: resolve it the careful way
        p = _safe_relpath(base, relative, resolved_base)
        try:
            st = os.stat(p)
        except OSError:
            return None
    return st if stat.S_ISREG(st.st_mode) else None


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def store_relative(value: Any, root: Path, built_in: Path, final: Path) -> Any:
    """``value`` (a summary: nested dicts, lists, strings) with every path inside the store written relative
    to its root, so a copied or moved store's manifests still name their own files: ``<root>/_checkpoints/
    stage_a/<key>`` becomes ``_checkpoints/stage_a/<key>``, and a path inside the temporary build folder
    ``built_in`` the one its file has once the artifact is ``final``. Other strings stay as they are."""
    if isinstance(value, dict):
        return {k: store_relative(v, root, built_in, final) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [store_relative(v, root, built_in, final) for v in value]
    if not isinstance(value, str) or not value.startswith(os.sep):
        return value
    path = Path(value)
    for base, becomes in ((built_in, final), (root, root)):
        try:
            return str((becomes / path.relative_to(base)).relative_to(root))
        except ValueError:
            continue
    return value


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON to ``path`` through a temporary file and an atomic rename.

    The temporary file is created exclusively and without following a link (a name planted in the folder
    cannot redirect the write), and the rename replaces a link at ``path`` rather than writing through it.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=2, sort_keys=True, default=str)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def real_dir(root: Path, *parts: str) -> Path:
    """``root/parts...``, each folder created if missing, refused if it is a symlink or not a folder.

    The store's own folders (``<stage>/``, ``.locks/``, ``.tmp/``, ``.damaged/``, ``_checkpoints/…``,
    ``_runs/``) are written through; a store may come from anyone, so a link planted in place of one of
    them must not redirect a write outside it (``lstat``: a link is never taken for the folder it names).
    """
    path = Path(root)
    try:
        path.mkdir(parents=True, exist_ok=True)
        for part in parts:
            path = path / part
            with contextlib.suppress(FileExistsError):
                os.mkdir(path)
            if not stat.S_ISDIR(os.lstat(path).st_mode):
                raise StoreError(f"{path} is a symlink or not a folder; kept does not write through it "
                                 f"(remove it to let the store recreate it)")
    except OSError as e:
        raise _store_write_error(Path(root), e) from e
    return path


def open_store_file(path: Path) -> int:
    """A read-write fd on the regular file ``path`` (created if missing), never through a symlink: a link
    (dangling or not) or anything but a regular file there is refused with a StoreError."""
    try:
        fd = os.open(path, os.O_CREAT | os.O_RDWR | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK, 0o644)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise StoreError(f"{path} is a symlink; kept does not write through it (remove it)") from e
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise StoreError(f"{path} is not a regular file; kept does not write through it (remove it)")
    return fd


@dataclass(frozen=True)
class Damage:
    reason: str


DAMAGED = ".damaged"  # <root>/<stage>/.damaged/<key>-<time>-<rand>/: damaged artifacts moved aside
TMP = ".tmp"  # <root>/<stage>/.tmp/<key>-<rand>/: artifacts being written, old copies being removed
LOCKS = ".locks"  # <root>/<stage>/.locks/<key>.lock: one flock per key
CHECKPOINTS = "_checkpoints"  # <root>/_checkpoints/<stage>/<key>/: resumable training state


def _symlinked_part(root: Path, *parts: str) -> Path | None:
    """The first of ``root/parts[0]``, ``root/parts[0]/parts[1]``, … that is a symlink, or None."""
    path = root
    for part in parts:
        path = path / part
        with contextlib.suppress(OSError):
            if stat.S_ISLNK(os.lstat(path).st_mode):
                return path
    return None


MAX_STORE_JSON_BYTES = 64 * 2**20  # a manifest of 100k files is ~12 MB; anything larger is not one of ours


def read_store_json(path: Path, max_bytes: int = MAX_STORE_JSON_BYTES) -> Any:
    """A JSON file of the store (a manifest, a run record), read the careful way: never through a symlink,
    only a regular file (a FIFO or a device planted there would hang the reader), at most ``max_bytes``.
    Raises OSError (missing, unreadable, a link, too large) or ValueError (not UTF-8 JSON, nested too deep)."""
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise OSError(errno.EINVAL, "not a regular file", str(path))
        if st.st_size > max_bytes:
            raise OSError(errno.EFBIG, f"{st.st_size} bytes, over the {max_bytes // 2**20} MiB a store file may have",
                          str(path))
        raw = f.read(max_bytes + 1)
    try:
        return json.loads(raw.decode("utf-8"))
    except RecursionError:
        raise ValueError("JSON nested too deep") from None


def _load_manifest(path: Path) -> tuple[dict[str, Any] | None, str]:
    """(manifest, "") or (None, why it is not usable): missing, unreadable, a link or not a regular file,
    too large, not JSON, not a JSON object."""
    try:
        m = read_store_json(path)
    except FileNotFoundError:
        return None, f"{path} is missing"
    except OSError as e:
        if e.errno == errno.ELOOP:
            return None, f"{path} is a symlink; refused (a manifest must be a file inside its artifact)"
        return None, f"{path} is unreadable ({e.strerror or e})"
    except ValueError as e:  # UnicodeDecodeError and json.JSONDecodeError are ValueErrors
        return None, f"{path} is not valid JSON ({str(e)[:200]})"
    if not isinstance(m, dict):
        return None, f"{path} is a JSON {type(m).__name__}, not an object"
    return m, ""


def manifest_problem(m: dict[str, Any], stage: str, key: str, where: Path | str = MANIFEST) -> str:
    """Why manifest ``m`` cannot be the manifest of ``stage/key`` ("" if it can): it must name that stage and
    key, list its files as ``{relative path: {"size": int, "sha256": str}}`` and its parents as
    ``{stage: key}``."""
    if m.get("stage") != stage or m.get("key") != key:
        return f"{where} names {m.get('stage')!r}/{m.get('key')!r}, not {stage}/{key}"
    files = m.get("files")
    if not isinstance(files, dict) or not all(
        isinstance(rel, str) and isinstance(info, dict) and type(info.get("size")) is int
        and isinstance(info.get("sha256"), str)
        for rel, info in files.items()
    ):
        return f"{where} has no valid \"files\" table ({{path: {{size, sha256}}}})"
    parents = m.get("parents", {})
    if not isinstance(parents, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in parents.items()):
        return f"{where} has no valid \"parents\" table ({{stage: key}})"
    return ""


def key_problem(m: dict[str, Any], stage: str, key: str) -> str:
    """Why ``key`` is not the hash of the stage, code version, config and parents manifest ``m`` records
    ("" if it is, or if ``m`` records no code version and config): a manifest that names another stage's
    parent, or another config, is not the computation its folder's key names."""
    if "code_version" not in m or "config" not in m:
        return ""
    expected = artifact_key(stage, m["code_version"], m["config"], m.get("parents", {}))
    if expected == key:
        return ""
    return (f"key {key[:12]} is not the hash of the recorded stage, code version, config and parents "
            f"({expected[:12]}): the manifest was edited")


def missing_outputs(patterns: list[str] | tuple[str, ...], files: Any) -> list[str]:
    """The declared output patterns (``fnmatch``, relative to the artifact) that no file of ``files`` matches."""
    names = list(files)
    return [p for p in patterns if not any(fnmatch.fnmatchcase(f, p) for f in names)]


def inputs_problem(m: dict[str, Any], expected: dict[str, Any]) -> str:
    """Why manifest ``m`` does not record the inputs ``expected`` (the caller's parents, config and code
    version) that its key stands for ("" if it does): reuse then never serves an artifact whose manifest
    claims other parents or another config than the computation the caller asks for."""
    for name in ("parents", "config", "code_version"):
        if name in expected and canonical_json(m.get(name)) != canonical_json(expected[name]):
            return f"its manifest records other {name} than the computation its key names: the manifest was edited"
    if missing := missing_outputs(expected.get("outputs") or (), m.get("files") or {}):
        return f"it lacks the declared output(s) {', '.join(missing)}"
    return ""


def files_digest(files: dict[str, Any]) -> str:
    """The content digest of a manifest's file table ({path: {size, sha256}}): what a child records of each
    parent (``parent_files``) and the run record of each stage, so an edit upstream breaks a recorded digest."""
    return digest({rel: [info.get("size"), info.get("sha256")] for rel, info in files.items()})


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
    def require_folder(self) -> None:
        """Raise StoreError if the root (or a folder above it) exists but is not a folder."""
        for p in (self.root, *self.root.parents):
            if p.exists():
                if not p.is_dir():
                    raise StoreError(
                        f"the artifact store {self.root} is not a folder ({p} is a file); "
                        "point KEPT_ARTIFACTS, --store or store.root at a folder"
                    )
                return

    def path_for(self, stage: str, key: str) -> Path:
        if not stage or "/" in stage or stage.startswith(".") or not key or "/" in key or key.startswith("."):
            raise StoreError(f"invalid artifact address {stage!r}/{key!r}")
        return self.root / stage / key

    def checkpoint_dir(self, stage: str, key: str) -> Path:
        return self.root / CHECKPOINTS / stage / key

    # ------------------------------------------------------------------ reading
    def read_manifest(self, stage: str, key: str) -> dict[str, Any] | None:
        """The parsed manifest, or None if it is missing, unreadable, not JSON or not a JSON object."""
        return _load_manifest(self.path_for(stage, key) / MANIFEST)[0]

    def check(self, stage: str, key: str, deep: bool = False, expected: dict[str, Any] | None = None) -> Damage | None:
        """Return why the artifact is not whole, or None if it is.

        Whole means: the manifest is a JSON object naming this stage and key, and every file it lists is
        there with its recorded size and sha256. The hash is checked through the per-user hash cache (a stat
        per file once a file is verified); ``deep`` re-hashes every file regardless of the cache.
        ``expected``: the parents / config / code version the caller computes this key from; a manifest that
        records others is damaged (what ``verify``'s key check finds, checked at every reuse).
        """
        folder = self.path_for(stage, key)
        linked = _symlinked_part(self.root, stage, key)
        if linked:
            return Damage(f"{linked} is a symlink; refused (an artifact must be a folder inside the store)")
        if not folder.is_dir():
            return Damage("missing")
        m, problem = _load_manifest(folder / MANIFEST)
        if m is None:
            return Damage(problem)
        problem = manifest_problem(m, stage, key, folder / MANIFEST) or (inputs_problem(m, expected) if expected else "")
        if problem:
            return Damage(problem)
        cache = shared_cache()
        resolved = folder.resolve()
        entries = []  # (relative path, stat stamp, expected sha256): the folder's signature in the cache
        resolved_dirs: dict[str, bool] = {}
        for rel, info in m["files"].items():
            try:
                st = _file_stat(folder, resolved, rel, resolved_dirs)
            except StoreError as e:
                return Damage(str(e))
            if st is None:
                return Damage(f"file {rel} is missing")
            if st.st_size != info["size"]:
                return Damage(f"file {rel} has {st.st_size} bytes, manifest says {info['size']}")
            entries.append((rel, stamp_of(st), info["sha256"]))
        if "files_digest" in m and m["files_digest"] != files_digest(m["files"]):
            return Damage(f"{folder / MANIFEST}: its files_digest does not match its file table: the manifest was edited")
        manifest_stamp = stamp_of((folder / MANIFEST).stat())
        signature, newest = folder_signature([*entries, (MANIFEST, manifest_stamp, "")])
        if not deep and cache.folder_verified(str(resolved), signature, newest):
            return None
        verified_at = time.time_ns()
        for rel, info in m["files"].items():
            p = _safe_relpath(folder, rel, resolved)
            try:
                actual = cache.sha256(p, trust_cache=not deep)
            except OSError as e:
                return Damage(f"file {rel} is unreadable ({e.strerror})")
            if actual != info["sha256"]:
                return Damage(f"file {rel} does not match its sha256 in the manifest")
        cache.remember_folder(str(resolved), signature, verified_at)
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
        dest = real_dir(self.root, stage, DAMAGED) / f"{key}-{int(time.time())}-{uuid.uuid4().hex[:6]}"
        log.warning("artifact %s/%s is damaged (%s); moving it to %s and recomputing", stage, key, reason, dest)
        try:
            os.rename(folder, dest)  # a symlinked artifact folder: the link itself moves, never its target
        except FileNotFoundError:
            pass  # another process already moved it
        except OSError as e:
            raise _store_write_error(self.root, e) from e

    def artifact_folders(self, stage: str | None = None) -> Iterator[tuple[str, str]]:
        """(stage, key) of every artifact folder in the store (or of one stage), whatever its manifest says."""
        if not self.root.is_dir():
            return
        stage_dirs = [self.root / stage] if stage else sorted(self.root.iterdir())
        for stage_dir in stage_dirs:
            if not stage_dir.is_dir() or stage_dir.name.startswith(("_", ".")):
                continue
            for art in sorted(stage_dir.iterdir()):
                if not art.name.startswith(".") and art.is_dir():
                    yield stage_dir.name, art.name

    def iter_manifests(self) -> Iterator[dict[str, Any]]:
        """Manifests of the artifact folders whose manifest is well-formed and names that folder.

        A damaged or foreign manifest (e.g. copied from another artifact) is left out: ``verify`` reports it.
        """
        for stage, key in self.artifact_folders():
            m = self.read_manifest(stage, key)
            if m is not None and not manifest_problem(m, stage, key):
                yield m

    def verify(self, stage: str | None = None, key: str | None = None) -> Iterator[tuple[Path, list[str]]]:
        """Walk the artifact folders (all, one stage's, or one) and yield (folder, problems) for each.

        Every file is re-hashed. Problems: the manifest is missing, not a JSON object, names another
        stage/key, lists a missing or changed file, names a parent folder that is not in the store, its key is
        not the hash of the stage, code version, config and parents it records, a parent's file table is not
        the one it recorded when it was made (``parent_files``), or it is not signed with this user's key
        (``kept_lib.engine.signing``): so an edit anywhere upstream breaks a recorded digest, and an edit of a
        leaf by anyone without the key breaks its signature.
        """
        folders = [(stage, key)] if stage and key else list(self.artifact_folders(stage))
        for st, k in folders:
            folder = self.path_for(st, k)
            damage = self.check(st, k, deep=True)
            problems = [] if damage is None else [damage.reason]
            m = self.read_manifest(st, k)
            if m is not None and not manifest_problem(m, st, k):
                recorded = m.get("parent_files") if isinstance(m.get("parent_files"), dict) else {}
                for pst, pk in m.get("parents", {}).items():
                    pstage = pst.split("#")[0]  # "evaluate#2": the third evaluate parent (ablations)
                    try:
                        parent = self.path_for(pstage, pk)
                    except StoreError as e:
                        problems.append(f"parent {pst}: {e}")
                        continue
                    if not (parent / MANIFEST).is_file():
                        problems.append(f"parent {pst}/{pk[:12]} is not in the store")
                        continue
                    pm = self.read_manifest(pstage, pk)  # a damaged parent is reported at its own folder
                    if pm is not None and pst in recorded and isinstance(pm.get("files"), dict) and (
                            pm.get("files_digest") or files_digest(pm["files"])) != recorded[pst]:
                        problems.append(f"parent {pst}/{pk[:12]}'s files are not the ones this artifact was made "
                                        "from (its file table changed: edited, or recomputed to other bytes)")
                if problem := key_problem(m, st, k):
                    problems.append(problem)
                if problem := signature_problem(m):
                    problems.append(problem)
            yield folder, problems

    def trust_problem(self, stage: str, key: str) -> str:
        """Why the artifact's numbers should not be believed as this user's ("" if nothing is wrong): damage,
        or a manifest not signed by this user's key (``kept show`` prints it above the numbers)."""
        damage = self.check(stage, key)
        if damage is not None:
            return damage.reason
        m = self.read_manifest(stage, key)
        return signature_problem(m) if m is not None else "the manifest is missing"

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
        """Hold the key's lock; while another process holds it, say so once and wait (interruptibly)."""
        lock_path = real_dir(self.root, stage, LOCKS) / f"{key}.lock"
        try:
            fd = open_store_file(lock_path)
        except OSError as e:
            raise _store_write_error(self.root, e) from e
        try:
            _wait_for_lock(fd, f"{stage}/{key[:12]}")
            _write_holder(fd)
            try:
                yield
            finally:
                fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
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
        if not force and self.check(stage, key, expected=manifest_fields) is None:
            return self.view(stage, key), "reused"  # no lock needed to read: a read-only store still serves hits
        with self._lock(stage, key):
            damage = self.check(stage, key, expected=manifest_fields)
            if damage is None and not force:
                return self.view(stage, key), "reused"
            status = "forced" if damage is None else ("computed" if damage.reason == "missing" else "repaired")
            self._remove_stale_tmp(stage, key)
            if damage is not None and damage.reason != "missing":
                self._quarantine(stage, key, damage.reason)
            tmp = real_dir(self.root, stage, TMP) / f"{key}-{uuid.uuid4().hex[:8]}"
            ckpt = real_dir(self.root, CHECKPOINTS, stage, key)
            try:
                tmp.mkdir()
            except OSError as e:
                raise _store_write_error(self.root, e) from e
            started = time.perf_counter()
            try:
                require_free_space(tmp, 0, f"stage {stage!r}")  # a full disk stops it before any work, not after
                summary = build(tmp, ckpt)
                files, stamps = self._hash_files(tmp)
                if missing := missing_outputs(manifest_fields.get("outputs") or (), files):
                    raise StageContractError(f"stage {stage!r} declares output(s) {', '.join(missing)} but wrote none "
                                             f"(its entry {manifest_fields.get('entry')} or its @stage(outputs=...) is wrong)")
                manifest = {
                    "schema": MANIFEST_SCHEMA,
                    "stage": stage,
                    "key": key,
                    **manifest_fields,
                    "files": files,
                    "files_digest": files_digest(files),
                    "parent_files": self._parent_files(manifest_fields.get("parents", {})),
                    "created": _utcnow(),
                    "seconds": round(time.perf_counter() - started, 3),
                    "summary": store_relative(summary or {}, self.root, tmp, self.path_for(stage, key)),
                    "environment": _environment(),
                }
                manifest[SIGNATURE] = sign(manifest)
                write_json_atomic(tmp / MANIFEST, manifest)
                self._commit(tmp, self.path_for(stage, key), replace=(status == "forced"))
            except BaseException as exc:
                full = None  # judged before the cleanup below frees the space the failed build took
                if isinstance(exc, Exception) and not isinstance(exc, (StageInputError, StoreError)):
                    full = disk_full_error(self.root, exc)
                shutil.rmtree(tmp, ignore_errors=True)
                if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EDQUOT):
                    raise _store_write_error(self.root, exc) from exc
                if full is not None:
                    raise full from exc
                raise
            shutil.rmtree(ckpt, ignore_errors=True)  # resumable state is no longer needed
            self._remember_hashes(self.path_for(stage, key), stamps)
            return self.view(stage, key), status

    def _parent_files(self, parents: dict[str, str]) -> dict[str, str]:
        """Each parent's ``files_digest`` as it is now (when its child is built from it)."""
        out = {}
        for name, pkey in parents.items():
            m = self.read_manifest(name.split("#")[0], pkey)
            if m is not None and isinstance(m.get("files"), dict):
                out[name] = m.get("files_digest") or files_digest(m["files"])
        return out

    def _remove_stale_tmp(self, stage: str, key: str) -> None:
        """Drop half-written folders of this key left by a killed process (we hold the key's lock)."""
        tmp_root = self.root / stage / TMP
        if tmp_root.is_dir() and not tmp_root.is_symlink():
            for stale in tmp_root.glob(f"{key}-*"):
                log.warning("removing %s, left half-written by an interrupted run", stale)
                shutil.rmtree(stale, ignore_errors=True)

    @staticmethod
    def _hash_files(folder: Path) -> tuple[dict[str, dict[str, Any]], dict[str, tuple]]:
        """The manifest's file table, and each file's (stat stamp, clock) when it was hashed."""
        files, stamps = {}, {}
        for p in sorted(folder.rglob("*")):
            if p.is_file() and p.name != MANIFEST:
                rel = p.relative_to(folder).as_posix()
                stamps[rel] = (stamp_of(p.stat()), time.time_ns())
                files[rel] = {"size": p.stat().st_size, "sha256": sha256_file(p)}
        return files, stamps

    @staticmethod
    def _remember_hashes(folder: Path, stamps: dict[str, tuple]) -> None:
        """Tell the hash cache what was just hashed, so the next check of this artifact only stats its files
        (a file whose stamp changed since it was hashed is left out and hashed on its next check)."""
        m, _ = _load_manifest(folder / MANIFEST)
        if m is None:
            return
        cache = shared_cache()
        for rel, info in m.get("files", {}).items():
            path = folder / rel
            with contextlib.suppress(OSError):
                if rel in stamps and stamp_of(path.stat()) == stamps[rel][0]:
                    cache.remember(os.path.abspath(path), stamps[rel][0], info["sha256"], stamps[rel][1])

    def _commit(self, tmp: Path, final: Path, replace: bool) -> None:
        if replace and final.exists():
            trash = real_dir(final.parent, TMP) / f"{final.name}-old-{uuid.uuid4().hex[:8]}"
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
            trash = real_dir(self.root, stage, TMP) / f"{key}-deleted-{uuid.uuid4().hex[:8]}"
            os.rename(folder, trash)
            shutil.rmtree(trash, ignore_errors=True)


class LockWaitInterrupted(StoreError):
    """The process is shutting down (SIGINT / SIGTERM) while waiting for another process's key lock."""


def _write_holder(fd: int) -> None:
    """Record who holds the lock (read by a process that has to wait for it)."""
    holder = {"pid": os.getpid(), "host": socket.gethostname(), "since": _utcnow()[:19] + "Z"}
    with contextlib.suppress(OSError):
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(holder).encode(), 0)


def _describe_holder(fd: int) -> str:
    try:
        holder = json.loads(os.pread(fd, 4096, 0) or b"{}")
        return f"held by pid {holder['pid']} on {holder['host']} since {holder['since']}"
    except (OSError, ValueError, TypeError, KeyError):
        return "held by another process"


_stop_waiting = threading.Event()


def stop_lock_waits() -> None:
    """Make every wait for another process's key lock in this process end (with ``LockWaitInterrupted``)."""
    _stop_waiting.set()


def interrupt_lock_waits_on_signals() -> None:
    """SIGINT and SIGTERM end lock waits in every thread, then act as before (KeyboardInterrupt; SIGTERM's
    previous handler, by default: terminate). Call from the main thread (the ``kept`` CLI does)."""

    def handler(signum, frame):
        stop_lock_waits()
        previous = previous_handlers[signum]
        if callable(previous):
            return previous(signum, frame)
        signal.signal(signum, previous if previous is not None else signal.SIG_DFL)
        os.kill(os.getpid(), signum)  # SIG_DFL: terminate as if we had not been here (flocks are released)
        return None

    handler.stops_lock_waits = True  # type: ignore[attr-defined]
    previous_handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig, previous in previous_handlers.items():
        if not getattr(previous, "stops_lock_waits", False):  # installed once per process
            signal.signal(sig, handler)
    _watch_signals_through_wakeup_fd()


_wakeup_watched = False


def _watch_signals_through_wakeup_fd() -> None:
    """Also end lock waits when SIGINT / SIGTERM arrive while someone else's handler is installed: Prefect
    swaps in its own SIGTERM handler during a flow run and calls the previous one only after its crash
    handling, which waits for the task thread that is waiting for the lock. The interpreter writes every
    signal's number to the wakeup fd whatever the Python handler, so a daemon thread reading it sees them."""
    global _wakeup_watched
    if _wakeup_watched:
        return
    try:
        read_end, write_end = os.pipe()
        os.set_blocking(write_end, False)
        previous = signal.set_wakeup_fd(write_end, warn_on_full_buffer=False)
    except (ValueError, OSError):  # not the main thread
        return
    if previous != -1:  # an event loop uses it: leave it to that loop
        signal.set_wakeup_fd(previous)
        os.close(read_end)
        os.close(write_end)
        return
    _wakeup_watched = True

    def watch() -> None:
        while data := os.read(read_end, 64):
            if signal.SIGINT in data or signal.SIGTERM in data:
                stop_lock_waits()

    threading.Thread(target=watch, name="kept-lock-wait-signals", daemon=True).start()


def _shutting_down() -> bool:
    """True once SIGINT / SIGTERM reached the process (``interrupt_lock_waits_on_signals``) or the main thread
    has stopped (the interpreter is joining worker threads): a stage waiting for a lock must then end."""
    return _stop_waiting.is_set() or not threading.main_thread().is_alive()


def _wait_for_lock(fd: int, what: str) -> None:
    """Take the lock on ``fd``; if another process holds it, log once who and since when, then poll.

    Polling (not a blocking flock) keeps the wait interruptible: in the main thread a signal's exception
    arrives in ``time.sleep``; in a worker thread the loop sees the main thread stop and raises.
    """
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return
    except BlockingIOError:
        pass
    log.warning("waiting for %s, %s", what, _describe_holder(fd))
    while True:
        if _shutting_down():
            raise LockWaitInterrupted(f"stopped waiting for {what}: the process is shutting down")
        time.sleep(LOCK_POLL_S)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            continue


#: What libraries that do their own I/O say when the disk is full: tokenizers and safetensors (Rust) raise a
#: plain Exception carrying the OS message ("No space left on device (os error 28)", "StorageFull").
_NO_SPACE_WORDS = ("no space left on device", "os error 28", "storagefull", "disk quota exceeded", "os error 122")
#: Below this much free space on the store's disk, a stage's failure is taken for a full disk (torch.save
#: says "unexpected pos 576 vs 534" or "file write failed"; pyarrow and others have their own wording);
#: the message keeps the library's own words.
FULL_DISK_FREE_BYTES = 64 * 2**20


def require_free_space(folder: Path, needed_bytes: int, what: str) -> None:
    """Raise the store's "full" StoreError unless ``folder``'s disk has ``needed_bytes`` plus
    ``FULL_DISK_FREE_BYTES`` free: a stage that knows what it will write checks before the work, not after.

    Args:
        folder: where the files go (a stage's ``ctx.out_dir``).
        needed_bytes: what it will write (0: only the margin every build needs).
        what: what is written, for the message ("stage 'stage_a''s merged model").
    """
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return  # no answer: the write itself will tell
    if free < needed_bytes + FULL_DISK_FREE_BYTES:
        need = f"{what} needs {needed_bytes / 2**20:,.0f} MiB + {FULL_DISK_FREE_BYTES // 2**20} MiB to spare"
        raise StoreError(f"the artifact store's disk ({folder}) is full: {free / 2**20:,.1f} MiB free, {need}; "
                         "free space or set KEPT_ARTIFACTS")


def disk_full_error(root: Path, exc: BaseException) -> StoreError | None:
    """The store's one-line "full" error if ``exc`` (or an exception it came from) is the disk filling up,
    else None: an OSError with ENOSPC / EDQUOT anywhere in its chain, a message in ``_NO_SPACE_WORDS``, or
    any failure while the store's disk has under ``FULL_DISK_FREE_BYTES`` free."""
    seen: set[int] = set()
    chain: BaseException | None = exc
    while chain is not None and id(chain) not in seen:
        seen.add(id(chain))
        if isinstance(chain, OSError) and chain.errno in (errno.ENOSPC, errno.EDQUOT):
            return _store_write_error(root, chain)
        text = str(chain).lower()
        if any(w in text for w in _NO_SPACE_WORDS):
            return StoreError(f"the artifact store {root} is full (a stage could not write: {type(chain).__name__}: "
                              f"{' '.join(str(chain).split())[:200]}); free space or set KEPT_ARTIFACTS")
        chain = chain.__cause__ or chain.__context__
    try:
        free = shutil.disk_usage(root).free
    except OSError:
        return None
    if free < FULL_DISK_FREE_BYTES:
        return StoreError(f"the artifact store {root} is full ({free / 2**20:.1f} MiB free; a stage failed with "
                          f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}); free space or set KEPT_ARTIFACTS")
    return None


def _store_write_error(root: Path, e: OSError) -> StoreError:
    if e.errno == errno.ENOSPC or e.errno == errno.EDQUOT:
        return StoreError(f"the artifact store {root} is full ({e.strerror}); free space or set KEPT_ARTIFACTS")
    if e.errno in (errno.ENOTDIR, errno.EEXIST) and not root.is_dir():
        return StoreError(f"the artifact store {root} is not a folder; point KEPT_ARTIFACTS or store.root at a folder")
    if e.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        return StoreError(
            f"the artifact store {root} is not writable ({e.strerror}: {e.filename}); "
            "point KEPT_ARTIFACTS or store.root at a writable folder"
        )
    return StoreError(f"cannot write to the artifact store {root}: {e}")

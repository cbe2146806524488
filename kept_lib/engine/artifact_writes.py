"""Writing artifacts into the store so that a reader never sees half of one.

An artifact is built into ``<root>/<stage>/.tmp/<key>-<random>/``, its files hashed and its manifest signed
and written there, and the folder renamed to its key only once every file and the manifest are on disk
(``build_artifact``, ``commit_folder``). A damaged artifact is moved aside to ``.damaged/`` before it is
rebuilt (``quarantine``); half-written folders a killed process left are removed (``remove_stale_tmp``).
The caller holds the key's lock (``kept_lib.engine.key_locks``).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import shutil
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from kept_lib.engine.artifact_checks import check_artifact
from kept_lib.engine.stage_api import StageInputError
from kept_lib.engine.hashcache import sha256_file, shared_cache, stamp_of
from kept_lib.engine.manifest import (MANIFEST, load_manifest, missing_outputs, new_manifest, parent_file_digests,
                                      store_relative)
from kept_lib.engine.store_errors import (StageContractError, StoreError, disk_full_error, require_free_space,
                                          store_write_error)
from kept_lib.engine.store_files import CHECKPOINTS, DAMAGED, TMP, artifact_path, fsync_dir, real_dir, write_json_atomic

log = logging.getLogger("kept.store")


def build_artifact(root: Path, stage: str, key: str, build: Callable[[Path, Path], dict[str, Any]],
                   manifest_fields: dict[str, Any], replace: bool) -> None:
    """Build ``stage/key`` into a temporary folder and commit it; on any failure nothing is committed.

    Args:
        root: the store's root folder.
        stage: stage name.
        key: the artifact key.
        build: ``build(out_dir, checkpoint_dir) -> summary``; writes the artifact's files into out_dir.
        manifest_fields: parents, config, code_version, ... recorded in the manifest.
        replace: replace a whole artifact already there (a forced rebuild), atomically.

    Raises:
        StoreError: the store is full or not writable (a library's own wording of a full disk included).
        StageContractError: the build wrote none of a declared output.
    """
    final = artifact_path(root, stage, key)
    tmp = real_dir(root, stage, TMP) / f"{key}-{uuid.uuid4().hex[:8]}"
    ckpt = real_dir(root, CHECKPOINTS, stage, key)
    try:
        tmp.mkdir()
    except OSError as e:
        raise store_write_error(root, e) from e
    started = time.perf_counter()
    try:
        require_free_space(tmp, 0, f"stage {stage!r}")  # a full disk stops it before any work, not after
        summary = build(tmp, ckpt)
        files, stamps = hash_files(tmp)
        if missing := missing_outputs(manifest_fields.get("outputs") or (), files):
            raise StageContractError(f"stage {stage!r} declares output(s) {', '.join(missing)} but wrote none "
                                     f"(its entry {manifest_fields.get('entry')} or its @stage(outputs=...) is wrong)")
        manifest = new_manifest(stage, key, manifest_fields, files,
                                parent_files=parent_file_digests(root, manifest_fields.get("parents", {})),
                                seconds=round(time.perf_counter() - started, 3),
                                summary=store_relative(summary or {}, root, tmp, final))
        write_json_atomic(tmp / MANIFEST, manifest)
        commit_folder(root, tmp, final, replace=replace)
    except BaseException as exc:
        full = None  # judged before the cleanup below frees the space the failed build took
        if isinstance(exc, Exception) and not isinstance(exc, (StageInputError, StoreError)):
            full = disk_full_error(root, exc)
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EDQUOT):
            raise store_write_error(root, exc) from exc
        if full is not None:
            raise full from exc
        raise
    shutil.rmtree(ckpt, ignore_errors=True)  # resumable state is no longer needed
    remember_hashes(final, stamps)


def hash_files(folder: Path) -> tuple[dict[str, dict[str, Any]], dict[str, tuple]]:
    """The manifest's file table, and each file's (stat stamp, clock) when it was hashed."""
    files, stamps = {}, {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name != MANIFEST:
            rel = p.relative_to(folder).as_posix()
            stamps[rel] = (stamp_of(p.stat()), time.time_ns())
            files[rel] = {"size": p.stat().st_size, "sha256": sha256_file(p)}
    return files, stamps


def remember_hashes(folder: Path, stamps: dict[str, tuple]) -> None:
    """Tell the hash cache what was just hashed, so the next check of this artifact only stats its files
    (a file whose stamp changed since it was hashed is left out and hashed on its next check)."""
    m, _ = load_manifest(folder / MANIFEST)
    if m is None:
        return
    cache = shared_cache()
    for rel, info in m.get("files", {}).items():
        path = folder / rel
        with contextlib.suppress(OSError):
            if rel in stamps and stamp_of(path.stat()) == stamps[rel][0]:
                cache.remember(os.path.abspath(path), stamps[rel][0], info["sha256"], stamps[rel][1])


def commit_folder(root: Path, tmp: Path, final: Path, replace: bool) -> None:
    """Rename the built folder ``tmp`` to ``final`` (an artifact of the store at ``root``), atomically."""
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
            if check_artifact(root, final.parent.name, final.name) is not None:
                raise
            shutil.rmtree(tmp, ignore_errors=True)
    fsync_dir(final.parent)


def remove_stale_tmp(root: Path, stage: str, key: str) -> None:
    """Drop half-written folders of this key left by a killed process (the caller holds the key's lock)."""
    tmp_root = root / stage / TMP
    if tmp_root.is_dir() and not tmp_root.is_symlink():
        for stale in tmp_root.glob(f"{key}-*"):
            log.warning("removing %s, left half-written by an interrupted run", stale)
            shutil.rmtree(stale, ignore_errors=True)


def quarantine(root: Path, stage: str, key: str, reason: str) -> None:
    """Move the damaged artifact ``stage/key`` aside to ``<stage>/.damaged/`` (with a warning saying why)."""
    folder = artifact_path(root, stage, key)
    dest = real_dir(root, stage, DAMAGED) / f"{key}-{int(time.time())}-{uuid.uuid4().hex[:6]}"
    log.warning("artifact %s/%s is damaged (%s); moving it to %s and recomputing", stage, key, reason, dest)
    try:
        os.rename(folder, dest)  # a symlinked artifact folder: the link itself moves, never its target
    except FileNotFoundError:
        pass  # another process already moved it
    except OSError as e:
        raise store_write_error(root, e) from e


def delete_artifact(root: Path, stage: str, key: str) -> None:
    """Remove the artifact ``stage/key`` (renamed into ``.tmp/`` first, so no reader sees it half-removed)."""
    folder = artifact_path(root, stage, key)
    if folder.exists():
        trash = real_dir(root, stage, TMP) / f"{key}-deleted-{uuid.uuid4().hex[:8]}"
        os.rename(folder, trash)
        shutil.rmtree(trash, ignore_errors=True)

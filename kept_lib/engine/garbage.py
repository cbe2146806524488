"""``kept gc``: find (and remove) what the store no longer needs.

Three kinds of garbage (docs/contracts.md, "Garbage collection"):

* leftovers of interrupted builds: ``<stage>/.tmp/<key>-…`` folders and ``_checkpoints/<stage>/<key>/``
  whose key no process is building (its lock is free) — a checkpoint is kept while its key is referenced
  and not yet committed, since a rerun resumes from it;
* damaged artifacts moved aside: ``<stage>/.damaged/…``;
* unreferenced artifacts: folders of the pipeline's stages that no root needs. The roots are the stages of
  the current plan (the config ``kept gc`` is given, the default config when none), the stages listed in
  any run record ``_runs/*.json`` (``only_plan`` drops these), and every artifact of a stage that is not in
  the pipeline (ablation tables, kept always); a root needs itself and, through the manifests' ``parents``,
  all its ancestors.

Nothing is removed while its key lock is held by another process (a build in progress). A symlink found
as garbage is removed itself, never what it points to, and an item is reported removed only once nothing
is left at its path.
"""

from __future__ import annotations

import fcntl
import os
import shutil
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from kept_lib.engine.lineage import all_runs, run_stages
from kept_lib.engine.store import ArtifactStore
from kept_lib.engine.store_files import CHECKPOINTS, DAMAGED, LOCKS, TMP


@dataclass(frozen=True)
class Garbage:
    path: Path
    reason: str  # "interrupted build", "damaged, moved aside", "unreferenced artifact", "stale checkpoint"
    bytes: int
    stage: str
    key: str  # the key whose lock guards it ("" for .damaged copies, which no process uses)


def _size(path: Path) -> int:
    if path.is_symlink():  # never walked: a planted link to / would make gc size the whole disk
        return 0
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file() and not p.is_symlink())


def needed_artifacts(store: ArtifactStore, roots: Iterable[tuple[str, str]]) -> set[tuple[str, str]]:
    """``roots`` and all their ancestors, through the parents their manifests record."""
    needed: set[tuple[str, str]] = set()
    stack = list(roots)
    while stack:
        stage, key = stack.pop()
        if (stage, key) in needed:
            continue
        needed.add((stage, key))
        m = store.read_manifest(stage, key) if "/" not in key and key and not key.startswith(".") else None
        parents = (m or {}).get("parents")
        if isinstance(parents, dict):
            stack.extend((p.split("#")[0], k) for p, k in parents.items() if isinstance(k, str))
    return needed


def find_garbage(
    store: ArtifactStore,
    pipeline_stages: Iterable[str],
    planned: Iterable[tuple[str, str]],
    only_plan: bool = False,
) -> list[Garbage]:
    """Everything ``kept gc`` would remove (see the module docstring for the rules)."""
    pipeline_stages = set(pipeline_stages)
    roots = set(planned)
    if not only_plan:
        roots |= {(s["stage"], s["key"]) for run in all_runs(store) for s in run_stages(run)}
    folders = list(store.artifact_folders())
    roots |= {(st, k) for st, k in folders if st not in pipeline_stages}
    needed = needed_artifacts(store, roots)
    found: list[Garbage] = []
    for st, k in folders:
        if (st, k) not in needed:
            path = store.root / st / k
            found.append(Garbage(path, "unreferenced artifact", _size(path), st, k))
    if store.root.is_dir():
        for stage_dir in sorted(p for p in store.root.iterdir() if p.is_dir() and not p.name.startswith(("_", "."))):
            for leftover in sorted((stage_dir / TMP).glob("*")) if (stage_dir / TMP).is_dir() else []:
                found.append(Garbage(leftover, "interrupted build", _size(leftover), stage_dir.name,
                                     leftover.name.split("-")[0]))
            for copy in sorted((stage_dir / DAMAGED).glob("*")) if (stage_dir / DAMAGED).is_dir() else []:
                found.append(Garbage(copy, "damaged, moved aside", _size(copy), stage_dir.name, ""))
        checkpoints = store.root / CHECKPOINTS
        for ckpt in sorted(checkpoints.glob("*/*")) if checkpoints.is_dir() else []:
            st, k = ckpt.parent.name, ckpt.name
            committed = store.read_manifest(st, k) is not None
            if committed or (st, k) not in needed:
                found.append(Garbage(ckpt, "stale checkpoint", _size(ckpt), st, k))
    return found


def _remove_now(store: ArtifactStore, item: Garbage) -> None:
    if os.path.islink(item.path) or not item.path.is_dir():
        # a planted link (or a stray file): the link goes, its target is not the store's to delete;
        # rmtree refuses links, and its ignore_errors would leave it while gc said "removed"
        os.unlink(item.path)
    elif item.reason == "unreferenced artifact":
        store.delete(item.stage, item.key)  # renamed away first: a reader never sees half a folder
    else:
        shutil.rmtree(item.path, ignore_errors=True)


@contextmanager
def _unless_locked(store: ArtifactStore, item: Garbage) -> Iterator[bool]:
    """Hold ``item``'s key lock for the block if no other process holds it: yields True (the lock is held,
    or the item has no lock), or False (another process is building that key; nothing is held)."""
    lock = store.root / item.stage / LOCKS / f"{item.key}.lock"
    if not item.key or not lock.is_file():
        yield True
        return
    try:
        fd = os.open(lock, os.O_RDWR | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError:  # a symlink planted as a lock (ELOOP) is no build in progress
        yield True
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def in_use(store: ArtifactStore, item: Garbage) -> bool:
    """Whether another process holds ``item``'s key lock right now (is building that key): what a dry run
    reports as "in use, kept" and ``remove`` leaves alone. The lock is taken and released at once."""
    with _unless_locked(store, item) as free:
        return not free


def remove(store: ArtifactStore, item: Garbage) -> str:
    """Remove one piece of garbage under its key's lock.

    Returns:
        ``"removed"`` (nothing is left at its path), ``"in use, kept"`` (another process holds the lock:
        it is building that key right now) or ``"could not remove (<why>)"`` (e.g. a read-only store).
    """
    with _unless_locked(store, item) as free:
        if not free:
            return "in use, kept"
        try:
            _remove_now(store, item)
        except OSError as e:
            return f"could not remove ({e.strerror})"
        return "could not remove (still there)" if os.path.lexists(item.path) else "removed"

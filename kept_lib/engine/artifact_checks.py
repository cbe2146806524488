"""Whether an artifact folder can be trusted: ``check_artifact`` (whole: its manifest names it and every file
it lists is there with its recorded size and sha256, the hash checked through the per-user stat-keyed cache,
``kept_lib.engine.hashcache``) and ``verify_artifact`` (``kept verify``: also its parents, its key and its
signature).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kept_lib.engine.artifact_keys import files_digest
from kept_lib.engine.hashcache import folder_signature, shared_cache, stamp_of
from kept_lib.engine.manifest import MANIFEST, inputs_problem, key_problem, load_manifest, manifest_problem
from kept_lib.engine.signing import signature_problem
from kept_lib.engine.store_errors import StoreError
from kept_lib.engine.store_files import artifact_path, file_stat, safe_relpath, symlinked_part


@dataclass(frozen=True)
class Damage:
    reason: str


def check_artifact(root: Path, stage: str, key: str, deep: bool = False,
                   expected: dict[str, Any] | None = None) -> Damage | None:
    """Why the artifact ``stage/key`` of the store at ``root`` is not whole, or None if it is.

    Whole means: the manifest is a JSON object naming this stage and key, and every file it lists is
    there with its recorded size and sha256. The hash is checked through the per-user hash cache (a stat
    per file once a file is verified); ``deep`` re-hashes every file regardless of the cache.
    ``expected``: the parents / config / code version the caller computes this key from; a manifest that
    records others is damaged (what ``verify``'s key check finds, checked at every reuse).
    """
    folder = artifact_path(root, stage, key)
    linked = symlinked_part(root, stage, key)
    if linked:
        return Damage(f"{linked} is a symlink; refused (an artifact must be a folder inside the store)")
    if not folder.is_dir():
        return Damage("missing")
    m, problem = load_manifest(folder / MANIFEST)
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
            st = file_stat(folder, resolved, rel, resolved_dirs)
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
        p = safe_relpath(folder, rel, resolved)
        try:
            actual = cache.sha256(p, trust_cache=not deep)
        except OSError as e:
            return Damage(f"file {rel} is unreadable ({e.strerror})")
        if actual != info["sha256"]:
            return Damage(f"file {rel} does not match its sha256 in the manifest")
    cache.remember_folder(str(resolved), signature, verified_at)
    return None


def verify_artifact(root: Path, stage: str, key: str) -> list[str]:
    """What is wrong with the artifact ``stage/key`` of the store at ``root`` (``[]``: nothing), every file
    re-hashed.

    Problems: the manifest is missing, not a JSON object, names another stage/key, lists a missing or
    changed file, names a parent folder that is not in the store, its key is not the hash of the stage, code
    version, config and parents it records, a parent's file table is not the one it recorded when it was
    made (``parent_files``), or it is not signed with this user's key (``kept_lib.engine.signing``): so an
    edit anywhere upstream breaks a recorded digest, and an edit of a leaf by anyone without the key breaks
    its signature.
    """
    damage = check_artifact(root, stage, key, deep=True)
    problems = [] if damage is None else [damage.reason]
    m = load_manifest(artifact_path(root, stage, key) / MANIFEST)[0]
    if m is not None and not manifest_problem(m, stage, key):
        recorded = m.get("parent_files") if isinstance(m.get("parent_files"), dict) else {}
        for pst, pk in m.get("parents", {}).items():
            pstage = pst.split("#")[0]  # "evaluate#2": the third evaluate parent (ablations)
            try:
                parent = artifact_path(root, pstage, pk)
            except StoreError as e:
                problems.append(f"parent {pst}: {e}")
                continue
            if not (parent / MANIFEST).is_file():
                problems.append(f"parent {pst}/{pk[:12]} is not in the store")
                continue
            pm = load_manifest(parent / MANIFEST)[0]  # a damaged parent is reported at its own folder
            if pm is not None and pst in recorded and isinstance(pm.get("files"), dict) and (
                    pm.get("files_digest") or files_digest(pm["files"])) != recorded[pst]:
                problems.append(f"parent {pst}/{pk[:12]}'s files are not the ones this artifact was made "
                                "from (its file table changed: edited, or recomputed to other bytes)")
        if problem := key_problem(m, stage, key):
            problems.append(problem)
        if problem := signature_problem(m):
            problems.append(problem)
    return problems

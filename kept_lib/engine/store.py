"""Content-addressed artifact store: ``<root>/<stage>/<key>/`` folders with a manifest.

``ArtifactStore`` composes the store's parts, each in its own module:

- ``artifact_keys``: the key of a computation and the digests a manifest records
- ``manifest``: what a manifest holds, how it is written and read, whether it names its folder
- ``artifact_checks``: whether an artifact is whole (``check``) and trustworthy (``verify``)
- ``artifact_writes``: build into ``.tmp/``, hash, sign, rename into place; move a damaged one aside
- ``key_locks``: the per-key lock two processes computing one key share, and the signals that end a wait
- ``store_files``: the folders on disk, read and written without following a planted link
- ``store_errors``: ``StoreError`` and its messages for a full, read-only or misplaced store

A hit is trusted only if the folder is whole (manifest present and naming its own folder's stage and key,
every listed file there with its recorded size and sha256, the hash checked through a per-user stat-keyed
cache, ``kept_lib.engine.hashcache``); a damaged folder is moved aside with a warning and recomputed.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from kept_lib.engine.artifact_checks import Damage, check_artifact, verify_artifact
from kept_lib.engine.artifact_writes import build_artifact, delete_artifact, quarantine, remove_stale_tmp
from kept_lib.engine.stage_api import ArtifactView
from kept_lib.engine.key_locks import key_lock
from kept_lib.engine.manifest import MANIFEST, load_manifest, manifest_problem
from kept_lib.engine.signing import signature_problem
from kept_lib.engine.store_errors import StoreError
from kept_lib.engine.store_files import CHECKPOINTS, artifact_path

STORE_ENV = "KEPT_ARTIFACTS"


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
        return artifact_path(self.root, stage, key)

    def checkpoint_dir(self, stage: str, key: str) -> Path:
        return self.root / CHECKPOINTS / stage / key

    # ------------------------------------------------------------------ reading
    def read_manifest(self, stage: str, key: str) -> dict[str, Any] | None:
        """The parsed manifest, or None if it is missing, unreadable, not JSON or not a JSON object."""
        return load_manifest(self.path_for(stage, key) / MANIFEST)[0]

    def check(self, stage: str, key: str, deep: bool = False, expected: dict[str, Any] | None = None) -> Damage | None:
        """Return why the artifact is not whole, or None if it is (``artifact_checks.check_artifact``).

        ``deep`` re-hashes every file regardless of the hash cache; ``expected``: the parents / config / code
        version the caller computes this key from (a manifest that records others is damaged).
        """
        return check_artifact(self.root, stage, key, deep=deep, expected=expected)

    def get(self, stage: str, key: str) -> ArtifactView | None:
        """The artifact if it exists and is whole; a damaged one is moved aside (with a warning) → None."""
        damage = self.check(stage, key)
        if damage is None:
            return self.view(stage, key)
        if damage.reason != "missing":
            quarantine(self.root, stage, key, damage.reason)
        return None

    def view(self, stage: str, key: str) -> ArtifactView:
        m = self.read_manifest(stage, key)
        if m is None:
            raise StoreError(f"no artifact {stage}/{key} in {self.root}")
        return ArtifactView(stage=stage, key=key, path=self.path_for(stage, key), manifest=m)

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
        """Walk the artifact folders (all, one stage's, or one) and yield (folder, problems) for each, every
        file re-hashed (``artifact_checks.verify_artifact`` says what a problem is)."""
        folders = [(stage, key)] if stage and key else list(self.artifact_folders(stage))
        for st, k in folders:
            yield self.path_for(st, k), verify_artifact(self.root, st, k)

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
    def compute(
        self,
        stage: str,
        key: str,
        build: Callable[[Path, Path], dict[str, Any]],
        manifest_fields: dict[str, Any],
        force: bool = False,
    ) -> tuple[ArtifactView, str]:
        """Return the artifact for (stage, key), building it if needed.

        A second process computing the same key waits for the first one's key lock and reuses its result;
        a damaged artifact is moved aside and rebuilt ("repaired").

        Args:
            stage: stage name.
            key: the artifact key (see ``artifact_keys.artifact_key``).
            build: ``build(out_dir, checkpoint_dir) -> summary``; writes the artifact's files into out_dir.
            manifest_fields: parents, config, code_version, ... recorded in the manifest.
            force: rebuild even if a whole artifact exists (it is replaced atomically).

        Returns:
            (view, status) with status ``"reused"``, ``"computed"``, ``"forced"`` or ``"repaired"``.
        """
        if not force and self.check(stage, key, expected=manifest_fields) is None:
            return self.view(stage, key), "reused"  # no lock needed to read: a read-only store still serves hits
        with key_lock(self.root, stage, key):
            damage = self.check(stage, key, expected=manifest_fields)
            if damage is None and not force:
                return self.view(stage, key), "reused"
            status = "forced" if damage is None else ("computed" if damage.reason == "missing" else "repaired")
            remove_stale_tmp(self.root, stage, key)
            if damage is not None and damage.reason != "missing":
                quarantine(self.root, stage, key, damage.reason)
            build_artifact(self.root, stage, key, build, manifest_fields, replace=(status == "forced"))
            return self.view(stage, key), status

    def delete(self, stage: str, key: str) -> None:
        delete_artifact(self.root, stage, key)

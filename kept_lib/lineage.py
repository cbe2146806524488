"""Run records and lineage: what a run computed or reused, and the parent tree of any artifact.

Lineage needs no database: every manifest names its parents' keys, so the tree is a walk of manifests.
Each ``kept run`` also writes ``<root>/_runs/<run_id>.json`` (and ``latest.json``) listing every stage
with its key and whether it was computed or reused, which the tree printout shows beside each node.
"""

from __future__ import annotations

import json
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from kept_lib.store import ArtifactStore, StoreError, digest, write_json_atomic

RUNS_DIR = "_runs"
# Config sections that are in no artifact key and cannot change a result (where the store is, progress bars,
# the task runner): left out of the config digest, so moving the store does not change it.
NON_RESULT_SECTIONS = ("store", "run")


def status_legend(run: dict[str, Any] | None, absent: str) -> str:
    """One line explaining the last-run status column; ``absent`` is how the column marks an untouched artifact."""
    which = f"run {run.get('run_id')}, {str(run.get('started', ''))[:19]}" if run else "none recorded"
    return (f"last run ({which}): what the latest `kept run` did with the artifact: computed | reused | "
            f"forced (recomputed on --force) | repaired (recomputed after damage) | {absent} (not part of it)")


def config_digest(cfg_dump: dict[str, Any]) -> str:
    """12 hex digits naming a whole pipeline config (a ``model_dump(mode="json")``), the ``store`` and ``run``
    sections left out. Run records store it; ``kept show`` / ``lineage`` print it; ``kept config --digest``
    looks it up."""
    return digest({k: v for k, v in cfg_dump.items() if k not in NON_RESULT_SECTIONS}, 12)


def artifact_config_digest(manifest: dict[str, Any]) -> str:
    """8 hex digits naming the resolved config sections in one artifact's key (the ``config`` column of lineage)."""
    return digest(manifest.get("config", {}), 8)


def iter_runs(store: ArtifactStore) -> list[dict[str, Any]]:
    """Every run record of the store (``latest.json`` excluded), oldest first; unreadable records are skipped."""
    runs = []
    for p in sorted((store.root / RUNS_DIR).glob("*.json")):
        if p.name == "latest.json":
            continue
        try:
            runs.append(json.loads(p.read_text(encoding="utf-8")))
        except (OSError, json.JSONDecodeError):
            continue
    return runs


def find_config_digest(store: ArtifactStore, prefix: str) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Runs whose whole-config digest and artifacts whose section digest start with ``prefix``.

    Returns:
        (run records, manifests), oldest first.
    """
    prefix = prefix.strip().lower()
    runs = [r for r in iter_runs(store) if str(r.get("config_digest", "")).startswith(prefix)]
    manifests = [m for m in store.iter_manifests() if artifact_config_digest(m).startswith(prefix)]
    return runs, sorted(manifests, key=lambda m: m.get("created", ""))


@dataclass
class RunRecord:
    """The record of one pipeline run, rewritten atomically after every stage (so a crash keeps it)."""

    store: ArtifactStore
    run_id: str = field(default_factory=lambda: datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:6])
    flow_run_id: str | None = None
    command: str = ""
    config_digest: str = ""
    stages: list[dict[str, Any]] = field(default_factory=list)
    started: str = field(default_factory=lambda: datetime.now(timezone.utc).isoformat())
    finished: str | None = None
    status: str = "running"

    @property
    def path(self) -> Path:
        return self.store.root / RUNS_DIR / f"{self.run_id}.json"

    def to_json(self) -> dict[str, Any]:
        return {
            "run_id": self.run_id,
            "flow_run_id": self.flow_run_id,
            "command": self.command,
            "config_digest": self.config_digest,
            "started": self.started,
            "finished": self.finished,
            "status": self.status,
            "stages": self.stages,
        }

    def save(self) -> None:
        write_json_atomic(self.path, self.to_json())
        write_json_atomic(self.store.root / RUNS_DIR / "latest.json", self.to_json())

    def add(self, stage: str, key: str, status: str, seconds: float) -> None:
        self.stages.append({"stage": stage, "key": key, "status": status, "seconds": round(seconds, 3)})
        self.save()

    def finish(self, status: str = "completed") -> None:
        self.status = status
        self.finished = datetime.now(timezone.utc).isoformat()
        self.save()


def latest_run(store: ArtifactStore) -> dict[str, Any] | None:
    p = store.root / RUNS_DIR / "latest.json"
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError:
        return None


def run_statuses(run: dict[str, Any] | None) -> dict[tuple[str, str], str]:
    if not run:
        return {}
    return {(s["stage"], s["key"]): s["status"] for s in run.get("stages", [])}


def resolve_target(store: ArtifactStore, target: str) -> tuple[str, str]:
    """A stage name (its artifact in the latest run) or an artifact address (``stage/key`` or key prefix)."""
    run = latest_run(store)
    if run and "/" not in target:
        for s in reversed(run.get("stages", [])):
            if s["stage"] == target:
                return s["stage"], s["key"]
    if "/" not in target:
        candidates = [m for m in store.iter_manifests() if m["stage"] == target]
        if candidates:
            newest = max(candidates, key=lambda m: m.get("created", ""))
            return newest["stage"], newest["key"]
    view = store.resolve(target)
    return view.stage, view.key


def lineage_tree(store: ArtifactStore, stage: str, key: str, statuses: dict[tuple[str, str], str] | None = None) -> str:
    """Text tree of an artifact and its ancestors: stage, key, config digest, created, last-run status."""
    statuses = statuses if statuses is not None else run_statuses(latest_run(store))
    lines: list[str] = []

    def label(st: str, k: str) -> str:
        m = store.read_manifest(st, k)
        if m is None:
            return f"{st} {k[:12]}  (missing from the store)"
        status = statuses.get((st, k))
        return (
            f"{st} {k[:12]}  config {artifact_config_digest(m)}  code {m.get('code_version', '?')[:8]}  "
            f"created {m.get('created', '?')[:19]}  {'last run: ' + status if status else 'not in last run'}"
        )

    expanded: set[tuple[str, str]] = set()  # a DAG, printed as a tree: each subtree is drawn once

    def walk(st: str, k: str, prefix: str, last: bool, root: bool) -> None:
        connector = "" if root else ("└── " if last else "├── ")
        if (st, k) in expanded:
            lines.append(prefix + connector + f"{st} {k[:12]}  (shown above)")
            return
        lines.append(prefix + connector + label(st, k))
        expanded.add((st, k))
        m = store.read_manifest(st, k) or {}
        parents = list((m.get("parents") or {}).items())
        child_prefix = prefix + ("" if root else ("    " if last else "│   "))
        for i, (pst, pk) in enumerate(parents):
            # "evaluate#2": the third evaluate parent of an artifact with several of one stage (ablations)
            walk(pst.split("#")[0], pk, child_prefix, i == len(parents) - 1, False)

    walk(stage, key, "", True, True)
    return "\n".join(lines)


def describe_artifact(store: ArtifactStore, stage: str, key: str) -> str:
    m = store.read_manifest(stage, key)
    if m is None:
        raise StoreError(f"no artifact {stage}/{key}")
    total = sum(f["size"] for f in m.get("files", {}).values())
    head = [
        f"artifact   {stage}/{key}",
        f"path       {store.path_for(stage, key)}",
        f"created    {m.get('created')}  ({m.get('seconds')} s to compute)",
        f"code       {m.get('code_version')}  ({len(m.get('code_modules', []))} modules)  entry {m.get('entry')}",
        f"parents    " + (", ".join(f"{p}/{k[:12]}" for p, k in m.get("parents", {}).items()) or "-"),
        f"files      {len(m.get('files', {}))} ({total / 1e6:.2f} MB)",
        "summary:",
        json.dumps(m.get("summary", {}), indent=2, sort_keys=True, default=str),
        "config:",
        json.dumps(m.get("config", {}), indent=2, sort_keys=True, default=str),
    ]
    return "\n".join(head)

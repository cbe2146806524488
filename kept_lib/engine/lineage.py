"""Run records and lineage: what a run computed or reused, and the parent tree of any artifact.

Lineage needs no database: every manifest names its parents' keys, so the tree is a walk of manifests.
Each ``kept run`` also writes ``<root>/_runs/<run_id>.json`` (and ``latest.json``) listing every stage
with its key and whether it was computed or reused, which the tree printout shows beside each node. On a
read-only store the record cannot be written: the run goes on (a fully cached run needs no write) with one
warning, and ``lineage`` shows "not in last run".
"""

from __future__ import annotations

import json
import logging
import os
import platform
import socket
import sys
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from kept_lib.engine.artifact_keys import digest, files_digest
from kept_lib.engine.manifest import key_problem
from kept_lib.engine.store import ArtifactStore
from kept_lib.engine.store_errors import StoreError
from kept_lib.engine.store_files import read_store_json, real_dir, write_json_atomic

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
    kept = {k: v for k, v in cfg_dump.items() if k not in NON_RESULT_SECTIONS}
    numerics = (cfg_dump.get("run") or {}).get("numerics", "native")
    if numerics != "native":  # the one `run` field that changes a result (it is in every key too)
        kept["run.numerics"] = numerics
    return digest(kept, 12)


def artifact_config_digest(manifest: dict[str, Any]) -> str:
    """8 hex digits naming the resolved config sections in one artifact's key (the ``config`` column of lineage)."""
    return digest(manifest.get("config", {}), 8)


def iter_runs(store: ArtifactStore) -> list[dict[str, Any]]:
    """Every run record of the store (``latest.json`` excluded), oldest first; unreadable records are skipped."""
    runs = []
    for p in sorted((store.root / RUNS_DIR).glob("*.json")):
        if p.name == "latest.json":
            continue
        if (run := read_run(p)) is not None:
            runs.append(run)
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

log = logging.getLogger("kept.lineage")

# Environment variables that decide how floating-point work is split and which kernels run: a run record
# names them beside the machine, so two runs' numbers that differ in the last digits can be told apart.
NUMERIC_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_CBWR", "ATEN_CPU_CAPABILITY",
               "CUBLAS_WORKSPACE_CONFIG")


def machine_facts() -> dict[str, Any]:
    """The machine a run ran on: host name, platform, CPUs, Python, and the numeric environment variables."""
    return {"host": socket.gethostname(), "platform": platform.platform(), "cpu_count": os.cpu_count(),
            "python": ".".join(map(str, sys.version_info[:3])),
            "numeric_env": {name: os.environ.get(name) for name in NUMERIC_ENV}}


def machine_text(machine: dict[str, Any] | None) -> str:
    """``host (Linux-6.1-x86_64, 2 CPUs, Python 3.11.7; OMP_NUM_THREADS=1)``: a machine record in one line."""
    if not isinstance(machine, dict) or not machine:
        return "not recorded"
    numeric = machine.get("numeric_env") if isinstance(machine.get("numeric_env"), dict) else {}
    set_vars = "; " + " ".join(f"{k}={v}" for k, v in numeric.items() if v is not None) if any(
        v is not None for v in numeric.values()) else ""
    return (f"{machine.get('host', '?')} ({machine.get('platform', '?')}, {machine.get('cpu_count', '?')} CPUs, "
            f"Python {machine.get('python', '?')}{set_vars})")


def result_overrides(overrides: list[str] | tuple[str, ...]) -> list[str]:
    """The overrides that can change a result: ``store.*`` and ``run.*`` ones (where the store is, progress
    bars) are left out, as they are of the config digest, but for ``run.numerics``, which changes the numbers."""
    return [o for o in overrides if o.partition("=")[0].strip() == "run.numerics"
            or o.partition("=")[0].strip().split(".")[0] not in NON_RESULT_SECTIONS]


@dataclass
class RunRecord:
    """The record of one pipeline run, rewritten atomically after every stage (so a crash keeps it)."""

    store: ArtifactStore
    run_id: str = field(default_factory=lambda: datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:6])
    flow_run_id: str | None = None
    command: str = ""
    config_digest: str = ""
    config_files: list[str] = field(default_factory=list)
    overrides: list[str] = field(default_factory=list)  # as given, less store.* / run.* (result_overrides)
    machine: dict[str, Any] = field(default_factory=machine_facts)
    stages: list[dict[str, Any]] = field(default_factory=list)
    started: str = field(default_factory=lambda: datetime.now(timezone.utc).isoformat())
    finished: str | None = None
    status: str = "running"
    unwritable: bool = False  # the store refused the record once: warned, not tried again

    @property
    def path(self) -> Path:
        return self.store.root / RUNS_DIR / f"{self.run_id}.json"

    def to_json(self) -> dict[str, Any]:
        return {
            "run_id": self.run_id,
            "flow_run_id": self.flow_run_id,
            "command": self.command,
            "config_digest": self.config_digest,
            "config_files": self.config_files,
            "overrides": result_overrides(self.overrides),
            "machine": self.machine,
            "started": self.started,
            "finished": self.finished,
            "status": self.status,
            "stages": self.stages,
        }

    def save(self) -> None:
        if self.unwritable:
            return
        try:
            runs = real_dir(self.store.root, RUNS_DIR)  # never a symlink planted in the store
            write_json_atomic(runs / f"{self.run_id}.json", self.to_json())
            write_json_atomic(runs / "latest.json", self.to_json())
        except (OSError, StoreError) as e:
            # A read-only store (a shared or mounted one) must still serve a fully cached run; a stage that
            # has to compute fails on its own with the store's "not writable" error. A symlinked _runs/ is
            # refused the same way (real_dir's StoreError), never written through.
            self.unwritable = True
            cause = e if isinstance(e, OSError) else e.__cause__
            reason = f"the store is not writable ({cause.strerror or cause})" if isinstance(cause, OSError) else str(e)
            log.warning("kept: the run record %s is not written: %s", self.path, reason)

    def add(self, stage: str, key: str, status: str, seconds: float, save: bool = True) -> None:
        """Append one stage's outcome; ``save``: rewrite the record now (a run that computes nothing saves once,
        at ``finish``)."""
        entry = {"stage": stage, "key": key, "status": status, "seconds": round(seconds, 3)}
        m = self.store.read_manifest(stage, key)
        if m is not None and isinstance(m.get("files"), dict):  # what the run saw: a later edit breaks it
            entry["files_digest"] = m.get("files_digest") or files_digest(m["files"])
        self.stages.append(entry)
        if save:
            self.save()

    def finish(self, status: str = "completed") -> None:
        self.status = status
        self.finished = datetime.now(timezone.utc).isoformat()
        self.save()


def read_run(path: Path) -> dict[str, Any] | None:
    """A run record, or None if it is unreadable or not a record (a damaged record is never fatal)."""
    try:
        run = read_store_json(path)  # no link, no FIFO, bounded: a store may come from anyone
    except (OSError, ValueError):
        return None
    return run if isinstance(run, dict) else None


def run_stages(run: dict[str, Any] | None) -> list[dict[str, Any]]:
    """The well-formed ``{"stage", "key", "status"}`` entries of a run record."""
    stages = (run or {}).get("stages")
    if not isinstance(stages, list):
        return []
    return [s for s in stages if isinstance(s, dict) and isinstance(s.get("stage"), str) and isinstance(s.get("key"), str)]


def latest_run(store: ArtifactStore) -> dict[str, Any] | None:
    return read_run(store.root / RUNS_DIR / "latest.json")


def all_runs(store: ArtifactStore) -> list[dict[str, Any]]:
    """Every readable run record in ``<root>/_runs/``."""
    folder = store.root / RUNS_DIR
    if not folder.is_dir():
        return []
    return [r for p in sorted(folder.glob("*.json")) if (r := read_run(p)) is not None]


def run_statuses(run: dict[str, Any] | None) -> dict[tuple[str, str], str]:
    return {(s["stage"], s["key"]): str(s.get("status")) for s in run_stages(run)}


def resolve_target(store: ArtifactStore, target: str) -> tuple[str, str]:
    """A stage name (its artifact in the latest run) or an artifact address (``stage/key`` or key prefix)."""
    run = latest_run(store)
    if run and "/" not in target:
        for s in reversed(run_stages(run)):
            if s["stage"] == target and store.read_manifest(s["stage"], s["key"]) is not None:
                return s["stage"], s["key"]
    if "/" not in target:
        candidates = [m for m in store.iter_manifests() if m["stage"] == target]
        if candidates:
            newest = max(candidates, key=lambda m: str(m.get("created", "")))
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
        forged = "  (EDITED: its key is not the hash of what it records; `kept verify`)" if key_problem(m, st, k) else ""
        return (
            f"{st} {k[:12]}  config {artifact_config_digest(m)}  code {str(m.get('code_version', '?'))[:8]}  "
            f"created {str(m.get('created', '?'))[:19]}  {'last run: ' + status if status else 'not in last run'}{forged}"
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
        parents = [(p, pk) for p, pk in (m.get("parents") if isinstance(m.get("parents"), dict) else {}).items()
                   if isinstance(pk, str)]
        child_prefix = prefix + ("" if root else ("    " if last else "│   "))
        for i, (pst, pk) in enumerate(parents):
            # "evaluate#2": the third evaluate parent of an artifact with several of one stage (ablations)
            walk(pst.split("#")[0], pk, child_prefix, i == len(parents) - 1, False)

    walk(stage, key, "", True, True)
    return "\n".join(lines)


def lineage_nodes(store: ArtifactStore, stage: str, key: str,
                  statuses: dict[tuple[str, str], str] | None = None) -> list[dict[str, Any]]:
    """The artifact and its ancestors once each, parents after children (``kept lineage --json``): what
    ``lineage_tree`` prints, as data. A missing ancestor is a node with ``"missing": true``."""
    statuses = statuses if statuses is not None else run_statuses(latest_run(store))
    nodes: list[dict[str, Any]] = []
    seen: set[tuple[str, str]] = set()
    todo = [(stage, key)]
    while todo:
        st, k = todo.pop(0)
        if (st, k) in seen:
            continue
        seen.add((st, k))
        m = store.read_manifest(st, k)
        if m is None:
            nodes.append({"stage": st, "key": k, "missing": True})
            continue
        parents = {p: pk for p, pk in (m.get("parents") if isinstance(m.get("parents"), dict) else {}).items()
                   if isinstance(pk, str)}
        nodes.append({"stage": st, "key": k, "missing": False, "config_digest": artifact_config_digest(m),
                      "code_version": m.get("code_version"), "created": m.get("created"),
                      "last_run": statuses.get((st, k)), "edited": bool(key_problem(m, st, k)), "parents": parents})
        todo.extend((p.split("#")[0], pk) for p, pk in parents.items())
    return nodes


def training_curves(store: ArtifactStore, stage: str, key: str) -> list[tuple[str, str, Path]]:
    """(stage, key, path) of every ``curves.png`` (the loss curves every training stage stores) in the
    artifact and its ancestors, the artifact first, then in the order the lineage tree prints them."""
    found: list[tuple[str, str, Path]] = []
    seen: set[tuple[str, str]] = set()

    def walk(st: str, k: str) -> None:
        if (st, k) in seen:
            return
        seen.add((st, k))
        m = store.read_manifest(st, k)
        if m is None:
            return
        if isinstance(m.get("files"), dict) and "curves.png" in m["files"]:
            found.append((st, k, store.path_for(st, k) / "curves.png"))
        for pst, pk in (m.get("parents") if isinstance(m.get("parents"), dict) else {}).items():
            if isinstance(pk, str):
                walk(pst.split("#")[0], pk)

    walk(stage, key)
    return found


def describe_artifact(store: ArtifactStore, stage: str, key: str) -> str:
    m = store.read_manifest(stage, key)
    if m is None:
        raise StoreError(f"no artifact {stage}/{key}")
    files = m.get("files") if isinstance(m.get("files"), dict) else {}
    parents = m.get("parents") if isinstance(m.get("parents"), dict) else {}
    total = sum(f.get("size", 0) for f in files.values() if isinstance(f, dict) and isinstance(f.get("size"), int))
    head = [
        f"artifact   {stage}/{key}",
        f"path       {store.path_for(stage, key)}",
        f"created    {m.get('created')}  ({m.get('seconds')} s to compute)",
        f"code       {m.get('code_version')}  ({len(m.get('code_modules', []))} modules)  entry {m.get('entry')}",
        "parents    " + (", ".join(f"{p}/{str(k)[:12]}" for p, k in parents.items()) or "-"),
        f"files      {len(files)} ({total / 1e6:.2f} MB)",
        "summary:",
        json.dumps(m.get("summary", {}), indent=2, sort_keys=True, default=str),
        "config:",
        json.dumps(m.get("config", {}), indent=2, sort_keys=True, default=str),
    ]
    return "\n".join(head)

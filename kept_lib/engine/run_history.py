"""Telling runs apart: which run made an artifact, what it was made with, and how two results' configs differ.

``kept show`` names the run that computed an artifact (``making_run``: the newest run record in ``_runs/``
that computed, forced or repaired it) with its config digest, config files, overrides, date, code version
and machine; ``kept runs`` lists the run history; ``kept diff`` compares two results' configs over every
section their lineage was made with. A stage computing in a run gets ``run_config_facts`` (the whole-config
digest, the fields that differ from the defaults, its code version, the machine) for the files that say
what made them, such as the evaluation report.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from kept_lib.engine.lineage import (NON_RESULT_SECTIONS, RUNS_DIR, config_digest, lineage_nodes, machine_facts,
                                     machine_text, read_run, run_stages)
from kept_lib.engine.store import ArtifactStore


# Statuses of a run-record stage entry that mean the run wrote the artifact (not "reused").
MADE = ("computed", "forced", "repaired")


def runs_newest_first(store: ArtifactStore) -> list[dict[str, Any]]:
    """Every readable run record, newest first (by start time, then id)."""
    folder = store.root / RUNS_DIR
    paths = sorted(folder.glob("*.json")) if folder.is_dir() else []
    runs = [r for p in paths if p.name != "latest.json" and (r := read_run(p)) is not None and r.get("run_id")]
    return sorted(runs, key=lambda r: (str(r.get("started", "")), str(r.get("run_id"))), reverse=True)


def run_did(run: dict[str, Any]) -> str:
    """What a run did, in words: ``kept-pipeline: 2 computed, 12 reused`` (``status`` when not completed)."""
    counts: dict[str, int] = {}
    for s in run_stages(run):
        counts[str(s.get("status"))] = counts.get(str(s.get("status")), 0) + 1
    made = ", ".join(f"{n} {status}" for status, n in counts.items()) or "no stage"
    status = run.get("status")
    return f"{run.get('command') or '?'}: {made}" + ("" if status == "completed" else f" ({status})")


def making_run(store: ArtifactStore, stage: str, key: str) -> dict[str, Any] | None:
    """The newest run record that wrote ``stage/key`` (computed, forced or repaired it), or None."""
    for run in runs_newest_first(store):
        if any(s["stage"] == stage and s["key"] == key and s.get("status") in MADE for s in run_stages(run)):
            return run
    return None


def provenance_facts(store: ArtifactStore, stage: str, key: str) -> dict[str, Any]:
    """What tells one result from another: the run that made it (its config digest, config files, overrides,
    date, machine) and the artifact's own code version, created time and environment (``kept show``)."""
    m = store.read_manifest(stage, key) or {}
    run = making_run(store, stage, key)
    env = m.get("environment") if isinstance(m.get("environment"), dict) else {}
    return {
        "run_id": (run or {}).get("run_id"),
        "run_config_digest": (run or {}).get("config_digest"),
        "config_files": (run or {}).get("config_files"),
        "overrides": (run or {}).get("overrides"),
        "run_started": (run or {}).get("started"),
        "machine": (run or {}).get("machine"),
        "created": m.get("created"),
        "code_version": m.get("code_version"),
        "environment": env,
    }


def provenance_lines(facts: dict[str, Any]) -> list[str]:
    """``provenance_facts`` as the aligned lines ``kept show`` prints."""
    env = facts.get("environment") or {}
    libraries = ", ".join(f"{k} {env[k]}" for k in ("torch", "transformers", "numpy") if k in env)
    if not facts.get("run_id"):
        made = "no run record in _runs/ names it computed (made by an ablation, another store, or an older kept)"
    elif facts.get("overrides") is None:  # a record from before runs kept their overrides
        made = f"run {facts['run_id']}, config digest {facts.get('run_config_digest')} (files and overrides not recorded)"
    else:
        overrides = " ".join(facts["overrides"]) or "none"
        files = ", ".join(Path(f).name for f in facts.get("config_files") or []) or "class defaults"
        made = f"run {facts['run_id']}, config digest {facts.get('run_config_digest')} ({files}; overrides {overrides})"
    machine = (machine_text(facts["machine"]) if facts.get("machine")
               else f"{env.get('platform', 'not recorded')}, {env.get('cpu_count', '?')} CPUs")
    return [
        f"made by    {made}",
        f"date       {str(facts.get('created') or '?')[:19].replace('T', ' ')} UTC",
        f"code       {facts.get('code_version')}",
        f"machine    {machine}" + (f"; {libraries}" if libraries else ""),
    ]


def flatten_config(tree: Any, prefix: str = "") -> dict[str, Any]:
    """``{"predict": {"top_k": 2}}`` -> ``{"predict.top_k": 2}`` (lists are values)."""
    if not isinstance(tree, dict):
        return {prefix: tree}
    out: dict[str, Any] = {}
    for k, v in tree.items():
        out.update(flatten_config(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def lineage_config(store: ArtifactStore, stage: str, key: str) -> dict[str, Any]:
    """Every config section the artifact and its ancestors were made with (``section -> values``): the part of
    a run's config its result depends on. A section two ancestors record differently keeps the nearest one."""
    sections: dict[str, Any] = {}
    for node in lineage_nodes(store, stage, key, statuses={}):
        m = store.read_manifest(node["stage"], node["key"]) or {}
        for name, values in (m.get("config") if isinstance(m.get("config"), dict) else {}).items():
            sections.setdefault(name, values)
    return sections


def config_differences(a: dict[str, Any], b: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    """(dotted field, value in a, value in b) for every field that differs; a field one side lacks is
    ``"(absent)"`` there. Sorted by field."""
    fa, fb = flatten_config(a), flatten_config(b)
    absent = "(absent)"
    return [(k, fa.get(k, absent), fb.get(k, absent)) for k in sorted(set(fa) | set(fb)) if fa.get(k, absent) != fb.get(k, absent)]


def run_config_facts(cfg: Any, code_version: str) -> dict[str, Any]:
    """What a stage computing under ``cfg`` can say about its run, from the config alone (so it is the same in
    every process of the run): the whole-config digest (as ``kept plan`` prints it), every field that differs
    from the config class's defaults (what runs with no config file) as ``key=value`` overrides would
    set it, the stage's code version, and the machine."""
    dump = cfg.model_dump(mode="json")
    try:
        defaults = type(cfg)().model_dump(mode="json")
    except Exception:  # noqa: BLE001 - a config class whose fields have no defaults: no differences to name
        defaults = {}
    result_part = {k: v for k, v in dump.items() if k not in NON_RESULT_SECTIONS}
    default_part = {k: v for k, v in defaults.items() if k not in NON_RESULT_SECTIONS}
    return {
        "config_digest": config_digest(dump),
        "differences_from_defaults": [f"{field}={json.dumps(value)}" for field, _, value in
                                      config_differences(default_part, result_part) if value != "(absent)"],
        "code_version": code_version,
        "machine": machine_facts(),
    }

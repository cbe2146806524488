"""What the ``kept`` subcommands share: the store and config an invocation names, the artifact a
target names (``show``, ``lineage``, ``results``, ``score``), plain-text tables and ``--json`` output,
and ``UsageError`` (``kept: <message>``, exit 2)."""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from typing import Any


def open_store(args):
    from kept_lib.engine.store import ArtifactStore

    return ArtifactStore(args.store) if args.store else ArtifactStore()


def load_definition_and_config(args):
    """Definition, validated config and plan — before any Prefect start-up, so bad input fails fast."""
    from kept_lib.engine.dag import load_definition

    definition = load_definition(args.pipeline)
    files = definition.config_files(args.config)
    overrides = list(args.overrides)
    if args.store:
        overrides.append(f"store.root={args.store}")
    cfg = definition.load_config(files, overrides)
    return definition, files, overrides, cfg


class UsageError(Exception):
    """A request that cannot be run as asked: ``kept: <message>``, exit 2, nothing started."""


def print_json(obj: Any) -> None:
    """``--json`` output: one document on stdout, keys sorted (stable for diffs and scripts)."""
    print(json.dumps(obj, indent=2, sort_keys=True, default=str))


def render_table(header: list[str], rows: list[list[str]]) -> str:
    """Plain-text columns with a header row (no trailing blanks)."""
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    return "\n".join("  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip() for r in [header, *rows])


def overrides_note(args) -> str:
    """`` (configs/x.yaml; overrides a=1 b=2)``: where a config came from, for output that names its digest."""
    files = ", ".join(args.config) or "default config"
    return f" ({files}; overrides {' '.join(args.overrides) if args.overrides else 'none'})"


def effective_store_note(cfg) -> str:
    """Where the store of ``cfg`` really is and why (``store.root`` null means the default, not "no store")."""
    from kept_lib.engine.store import STORE_ENV, ArtifactStore, configured_root

    root = ArtifactStore.for_config(cfg).root
    why = "--store or store.root" if configured_root(cfg) else (f"${STORE_ENV}" if os.environ.get(STORE_ENV) else "default ./artifacts")
    return f"effective root: {root} (from {why})"


@dataclass(frozen=True)
class Target:
    """The artifact a ``show`` / ``lineage`` target names, and how it was chosen (for the output's header)."""

    store: Any  # ArtifactStore
    stage: str
    key: str
    origin: str  # "planned by config digest ... (files; overrides ...)", "named by address", ...


def resolve_planned(args, target: str) -> Target:
    """A pipeline stage -> the artifact the config (+ overrides) plans; ``STAGE/KEY`` or a key prefix -> that
    artifact; a stage outside the pipeline (``ablation``) -> its newest artifact. Never the last run's variant."""
    from kept_lib.engine.lineage import config_digest, resolve_target
    from kept_lib.engine.dag import plan
    from kept_lib.engine.store import ArtifactStore, StoreError

    definition, _, _, cfg = load_definition_and_config(args)
    store = ArtifactStore.for_config(cfg)
    if "/" not in target and target in definition.graph.names:
        the_plan = plan(definition.graph, cfg, until=target)
        planned = the_plan.get(target)
        digest12 = config_digest(cfg.model_dump(mode="json"))
        if planned is None:
            raise StoreError(f"stage {target!r} is switched off by this config (config digest {digest12}); "
                             "name an artifact as STAGE/KEY instead")
        if store.check(target, planned.key) is not None:
            raise StoreError(f"{target}/{planned.key[:12]}, the artifact config digest {digest12}{overrides_note(args)} "
                             f"plans, is not in the store {store.root}; `kept run --until {target}` with the same "
                             f"config computes it, `kept artifacts --stage {target}` lists the stored ones")
        return Target(store, target, planned.key, f"planned by config digest {digest12}{overrides_note(args)}")
    if "/" not in target and not any(m["stage"] == target for m in store.iter_manifests()):
        if not re.fullmatch(r"[0-9a-f]{4,64}", target):
            raise StoreError(f"unknown stage {target!r}: the pipeline's stages are {', '.join(definition.graph.names)}"
                             f" (or give STAGE/KEY, or a key prefix)")
        view = store.resolve(target)
        return Target(store, view.stage, view.key, "named by key")
    if "/" in target:
        view = store.resolve(target)
        return Target(store, view.stage, view.key, "named by address")
    stage, key = resolve_target(store, target)  # an artifact stage outside the pipeline graph, e.g. ablation
    return Target(store, stage, key, f"the newest {stage} artifact in the store (no pipeline stage plans it)")

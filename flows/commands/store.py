"""``kept config``, ``verify`` and ``gc``: the resolved config (and the runs and artifacts with its
digest), checking every artifact folder, and removing what no run needs."""

from __future__ import annotations

import json
import re
import sys

from flows.commands.common import (effective_store_note, load_definition_and_config, open_store, overrides_note,
                                   print_json, render_table)


def cmd_config(args) -> int:
    from kept_lib.engine.config_loading import dump_yaml
    from kept_lib.engine.lineage import config_digest

    if args.digest:
        return _lookup_digest(args)
    _, _, _, cfg = load_definition_and_config(args)
    text = dump_yaml(cfg)
    # The YAML stays a valid config (`kept config > my.yaml; kept run -c my.yaml`): the effective root is a comment.
    text = re.sub(r"^(store:\n  root: .*)$", lambda m: f"{m.group(1)}  # {effective_store_note(cfg)}", text,
                  count=1, flags=re.M)
    print(f"# config digest {config_digest(cfg.model_dump(mode='json'))}{overrides_note(args)}")
    print(text, end="")
    return 0


def _lookup_digest(args) -> int:
    """``kept config --digest D``: the runs (whole-config digest) and artifacts (section digest) that match."""
    from kept_lib.engine.lineage import artifact_config_digest, find_config_digest
    from kept_lib.engine.store import ArtifactStore

    _, _, _, cfg = load_definition_and_config(args)
    store = ArtifactStore.for_config(cfg)
    runs, manifests = find_config_digest(store, args.digest)
    if not runs and not manifests:
        print(f"kept: no run or artifact in {store.root} has a config digest starting with {args.digest!r}",
              file=sys.stderr)
        return 2
    if runs:
        print(f"runs with config digest {args.digest}* (the whole config; `kept show`/`plan` print it):")
        print(render_table(["run", "config digest", "started", "status", "command"],
                     [[r.get("run_id", "?"), r.get("config_digest", "?"), str(r.get("started", ""))[:19],
                       r.get("status", "?"), r.get("command", "")] for r in runs]))
    if manifests:
        print(f"artifacts with config digest {args.digest}* (their own config sections; `kept lineage` prints it):")
        print(render_table(["stage", "key", "config digest", "created", "sections"],
                     [[m["stage"], m["key"][:12], artifact_config_digest(m), str(m.get("created", ""))[:19],
                       ", ".join(m.get("config", {}))] for m in manifests]))
        if len(manifests) == 1:
            print(json.dumps(manifests[0].get("config", {}), indent=2, sort_keys=True))
    return 0


def _verify_folders(store, target: str | None) -> list[tuple[str, str]]:
    """The artifact folders ``kept verify`` checks: all, a stage's (``clips``), or those matching ``stage/key-prefix``
    or a bare key prefix. Folders, not manifests: a folder whose manifest is damaged or foreign is still found."""
    from kept_lib.engine.store import StoreError

    folders = list(store.artifact_folders())
    if not target:
        return folders
    stage, _, prefix = target.strip("/").rpartition("/")
    if not stage and any(st == prefix for st, _ in folders):
        return [(st, k) for st, k in folders if st == prefix]
    matches = [(st, k) for st, k in folders if k.startswith(prefix) and (not stage or st == stage)]
    if not matches:
        raise StoreError(f"no artifact folder matches {target!r} in {store.root}")
    return matches


def cmd_verify(args) -> int:
    store = open_store(args)
    store.require_folder()
    folders = _verify_folders(store, args.artifact)
    bad = 0
    verdicts = []
    for st, k in folders:
        for folder, problems in store.verify(st, k):
            verdicts.append({"folder": str(folder), "stage": st, "key": k, "ok": not problems, "problems": list(problems)})
            if not args.json:
                print(f"{folder}  {'ok' if not problems else 'DAMAGED: ' + '; '.join(problems)}")
            bad += bool(problems)
    if args.json:
        print_json({"store": str(store.root), "checked": len(folders), "damaged": bad, "folders": verdicts})
    print(f"{len(folders)} artifact folder(s) checked, {bad} damaged" if folders else f"(no artifacts in {store.root})",
          file=sys.stderr)
    return 1 if bad else 0


def cmd_gc(args) -> int:
    from kept_lib.engine.garbage import find_garbage, in_use, remove
    from kept_lib.engine.dag import plan
    from kept_lib.engine.store import ArtifactStore

    definition, _, _, cfg = load_definition_and_config(args)
    store = ArtifactStore.for_config(cfg)
    store.require_folder()
    planned = [(s.name, s.key) for s in plan(definition.graph, cfg).stages]
    garbage = find_garbage(store, definition.graph.names, planned, only_plan=args.only_plan)
    removed = freed = 0
    busy = [] if args.yes else [g for g in garbage if in_use(store, g)]  # a build in progress in another process
    for item in garbage:
        if args.yes:
            verb = remove(store, item)  # "removed" only once nothing is left at the path
            done = verb == "removed"
            removed += done
            freed += item.bytes if done else 0
        else:
            verb = "in use, kept" if item in busy else "would remove"
        print(f"{verb}  {item.path}  ({item.reason}, {item.bytes / 1e6:.2f} MB)")
    if args.yes:
        print(f"removed {removed} of {len(garbage)} ({freed / 1e6:.2f} MB)", file=sys.stderr)
    else:
        total = sum(g.bytes for g in garbage if g not in busy) / 1e6
        print(f"{len(garbage) - len(busy)} to remove ({total:.2f} MB); dry run: `kept gc --yes` removes them", file=sys.stderr)
    return 0

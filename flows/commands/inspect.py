"""``kept show``, ``lineage``, ``artifacts``, ``runs``, ``diff`` and ``render-scene``: reading what the
store holds and how it was made, without changing it."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from flows.commands.common import Target, open_store, print_json, render_table, resolve_planned


def cmd_lineage(args) -> int:
    from kept_lib.engine.lineage import latest_run, lineage_tree, status_legend

    t = resolve_planned(args, args.target)
    if args.json:
        from kept_lib.engine.lineage import lineage_nodes

        print_json({"artifact": f"{t.stage}/{t.key}", "origin": t.origin, "nodes": lineage_nodes(t.store, t.stage, t.key)})
        return 0
    print(lineage_tree(t.store, t.stage, t.key))
    print(f"\n{t.stage}/{t.key[:12]}: {t.origin}\ncolumns: stage, key, config digest of the artifact's own config "
          f"sections (`kept config --digest D`), code version, created, last-run status\n"
          f"{status_legend(latest_run(t.store), 'not in last run')}")
    return 0


def cmd_artifacts(args) -> int:
    from kept_lib.engine.lineage import latest_run, run_statuses, status_legend

    store = open_store(args)
    run = latest_run(store)
    statuses = run_statuses(run)
    rows = [m for m in store.iter_manifests() if not args.stage or m["stage"] == args.stage]
    if args.json:
        print_json({"store": str(store.root), "last_run": (run or {}).get("run_id"), "artifacts": [
            {"stage": m["stage"], "key": m["key"], "created": m.get("created"),
             "bytes": sum(f.get("size", 0) for f in m.get("files", {}).values() if isinstance(f, dict)),
             "seconds": m.get("seconds"), "last_run": statuses.get((m["stage"], m["key"]))}
            for m in sorted(rows, key=lambda m: (m["stage"], str(m.get("created", ""))))]})
        return 0
    if not rows:
        print(f"(no artifacts in {store.root})")
        return 0
    table = []
    for m in sorted(rows, key=lambda m: (m["stage"], m.get("created", ""))):
        size = sum(f["size"] for f in m.get("files", {}).values()) / 1e6
        st = statuses.get((m["stage"], m["key"]), "-")
        table.append([m["stage"], m["key"][:12], m.get("created", "")[:19], f"{size:.2f} MB", f"{m.get('seconds', 0):.1f} s", st])
    print(render_table(["stage", "key", "created", "size", "compute time", "last run"], table))
    print(f"\n{len(rows)} artifacts in {store.root}\n{status_legend(run, '-')}")
    return 0


def cmd_show(args) -> int:
    from kept_lib.engine.lineage import describe_artifact, training_curves
    from kept_lib.engine.run_history import provenance_facts, provenance_lines

    t = resolve_planned(args, args.artifact)
    manifest = t.store.read_manifest(t.stage, t.key)
    if args.json:
        print(json.dumps(manifest, indent=2, sort_keys=True, default=str))
        return 0
    print(f"{t.stage}/{t.key}: {t.origin}")
    if problem := t.store.trust_problem(t.stage, t.key):  # before any number: it may not be what it claims
        print(f"WARNING    do not trust these numbers: {problem} (`kept verify {t.stage}/{t.key[:12]}`)")
    made_by = provenance_lines(provenance_facts(t.store, t.stage, t.key))  # made by, date, code, machine
    made_by += _numerics_lines(manifest)
    made_by += [f"curves     {st}/{k[:12]}: {path}" for st, k, path in training_curves(t.store, t.stage, t.key)]
    if t.stage == "evaluate":
        return _show_evaluate(t, manifest, made_by)
    print("\n".join(line for line in made_by if line.startswith(("made by", "machine", "numerics", "NOTE", "curves"))))  # describe has the rest
    print(describe_artifact(t.store, t.stage, t.key))
    return 0


def _numerics_lines(manifest: dict | None) -> list[str]:
    """The artifact's numeric environment, and a NOTE when it is not the one of the run the docs quote
    (docs/results.json of this checkout)."""
    from kept_lib.engine.numerics import numerics_lines

    quoted, docs = None, Path(__file__).resolve().parents[2] / "docs" / "results.json"
    try:
        if docs.is_file() and docs.stat().st_size < 4_000_000:  # the checkout's own file, read bounded anyway
            quoted = json.loads(docs.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        quoted = None
    env = (manifest or {}).get("environment")
    return numerics_lines(env.get("numerics") if isinstance(env, dict) else None, quoted)


def _show_evaluate(t: Target, manifest: dict, made_by: list[str]) -> int:
    """``kept show evaluate``: what the result is, which run made it (config digest, overrides, date, code,
    machine), where its report is, and its table (``--json``: the manifest)."""
    from kept_lib.evaluation.provenance import evaluation_provenance, provenance_lines

    folder = t.store.path_for(t.stage, t.key)
    print(f"report     {folder / 'report.html'}")
    print("\n".join(made_by))
    if not (folder / "provenance.json").is_file():  # an artifact from before table.md named what it is
        parents = {p: t.store.read_manifest(p.split("#")[0], k) for p, k in (manifest.get("parents") or {}).items()}
        for line in provenance_lines(evaluation_provenance(t.key, manifest.get("config", {}), parents)):
            print(line)
    print()
    table = folder / "table.md"
    print(table.read_text(encoding="utf-8") if table.is_file() else f"(no table.md in {folder})")
    print(f"(the whole manifest: `kept show evaluate/{t.key[:12]} --json`)")
    return 0


def cmd_runs(args) -> int:
    """``kept runs``: the store's run records (``_runs/``), newest first."""
    from kept_lib.engine.lineage import machine_text
    from kept_lib.engine.run_history import run_did, runs_newest_first

    store = open_store(args)
    runs = runs_newest_first(store)
    shown = runs[: args.limit] if args.limit > 0 else runs
    if args.json:
        print_json({"store": str(store.root), "n_runs": len(runs), "runs": shown})
        return 0
    if not runs:
        print(f"(no run recorded in {store.root / '_runs'})")
        return 0
    print(render_table(["run", "started (UTC)", "config digest", "overrides", "what it did"],
                 [[r["run_id"], str(r.get("started", ""))[:19].replace("T", " "), r.get("config_digest") or "?",
                   " ".join(r.get("overrides") or []) or ("none" if "overrides" in r else "(not recorded)"), run_did(r)]
                  for r in shown]))
    machines = {machine_text(r.get("machine")) for r in shown if r.get("machine")}
    print(f"\n{len(shown)} of {len(runs)} runs in {store.root / '_runs'}"
          + (f"; machine: {machines.pop()}" if len(machines) == 1 else "")
          + "; `kept show STAGE/KEY` says which run made an artifact, `kept runs --json` has every stage of each")
    return 0


def _diff_target(store, text: str) -> tuple[str, dict]:
    """An evaluate artifact named by address, key prefix or run id: (key, its manifest)."""
    from kept_lib.engine.lineage import run_stages
    from kept_lib.engine.run_history import runs_newest_first
    from kept_lib.engine.store import StoreError

    for run in runs_newest_first(store):
        if run["run_id"] == text:
            evaluates = [s for s in run_stages(run) if s["stage"] == "evaluate"]
            if not evaluates:
                raise StoreError(f"run {text} has no evaluate stage (it did {run.get('command')!r}); name an evaluate artifact")
            text = f"evaluate/{evaluates[-1]['key']}"
            break
    view = store.resolve(text if "/" in text else f"evaluate/{text}")
    if view.stage != "evaluate":
        raise StoreError(f"{text}: {view.stage}/{view.key[:12]} is not an evaluate artifact")
    return view.key, view.manifest


def cmd_diff(args) -> int:
    """``kept diff A B``: two evaluate results side by side, what differs in them, and the config diff."""
    import pandas as pd

    from kept_lib.engine.run_history import config_differences, lineage_config, provenance_facts, provenance_lines
    from kept_lib.engine.store import StoreError

    store = open_store(args)
    store.require_folder()
    sides = [_diff_target(store, args.a), _diff_target(store, args.b)]
    for name, (key, _) in zip("AB", sides):
        print(f"{name}: evaluate/{key}")
        for line in provenance_lines(provenance_facts(store, "evaluate", key)):
            print(f"   {line}")
    tables = []
    for key, _ in sides:
        if (damage := store.check("evaluate", key)) is not None:  # never read numbers from a folder that is not whole
            raise StoreError(f"evaluate/{key[:12]} is not whole ({damage.reason}); `kept verify evaluate/{key[:12]}`")
        path = store.path_for("evaluate", key) / "table.parquet"
        if not path.is_file():
            raise StoreError(f"evaluate/{key[:12]} has no table.parquet (an artifact from an older kept); rerun its evaluate")
        try:
            tables.append(pd.read_parquet(path))
        except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a corrupt file
            raise StoreError(f"evaluate/{key[:12]}/table.parquet is unreadable ({type(e).__name__})") from None
    columns = ["L2_1s", "L2_2s", "L2_3s", "L2_avg", "Col_avg"]
    for protocol in dict.fromkeys([*tables[0]["protocol"], *tables[1]["protocol"]]):
        rows_a, rows_b = (t[t["protocol"] == protocol].set_index("method") for t in tables)
        print(f"\n{protocol}: A -> B (B - A); L2 in m, collision in %")
        rows = []
        for method in dict.fromkeys([*rows_a.index, *rows_b.index]):
            cells = [method]
            for c in columns:
                va = rows_a[c].get(method) if c in rows_a else None
                vb = rows_b[c].get(method) if c in rows_b else None
                cells.append(_diff_cell(va, vb))
            n = [int(r["n_samples"].get(method)) if method in r.index else "-" for r in (rows_a, rows_b)]
            cells.append(f"{n[0]}" if n[0] == n[1] else f"{n[0]} -> {n[1]}")
            rows.append(cells)
        print(render_table(["method", *columns, "n_samples"], rows))
    differences = config_differences(lineage_config(store, "evaluate", sides[0][0]), lineage_config(store, "evaluate", sides[1][0]))
    print(f"\nconfig diff (every section the two results were made with; {len(differences)} field(s) differ):")
    for field, va, vb in differences:
        print(f"  {field}: {json.dumps(va, default=str)} -> {json.dumps(vb, default=str)}")
    if not differences:
        print("  (none: the same config; the results differ only if the code or the machine did)")
    return 0


def _diff_cell(a, b) -> str:
    """``5.00 -> 4.20 (-0.80)``; one side missing: ``- -> 4.20``; equal: ``5.00 (=)``."""
    a, b = (None if v is None or v != v else float(v) for v in (a, b))  # NaN != NaN: a metric not computed
    if a is None and b is None:
        return "-"
    if a is None or b is None:
        return f"{'-' if a is None else f'{a:.2f}'} -> {'-' if b is None else f'{b:.2f}'}"
    return f"{a:.2f} (=)" if a == b else f"{a:.2f} -> {b:.2f} ({b - a:+.2f})"


def cmd_render_scene(args) -> int:
    from kept_lib.synthetic.view import render_scene_preview

    if args.dataroot:
        dataroot, version = Path(args.dataroot), args.version or "v1.0-mini"
    else:
        from kept_lib.dataset import get_dataroot
        from kept_lib.engine.lineage import resolve_target

        store = open_store(args)
        stage, key = resolve_target(store, "dataset")
        dataroot, version = get_dataroot(store.view(stage, key))
    from kept_lib.dataset.dataroot import check_nuscenes_paths

    check_nuscenes_paths(dataroot, version)  # a wrong --dataroot: one line naming what is missing
    out = Path(args.out or f"{args.scene}.png")
    try:
        render_scene_preview(dataroot, version, args.scene, out, every=args.every)
    except ValueError as e:  # unknown scene, bad --every or --out suffix: the user's input, one line
        print(f"kept: render-scene: {e}", file=sys.stderr)
        return 2
    print(out)
    return 0

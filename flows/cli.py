"""The ``kept`` command line.

    kept run [--config FILE ...] [key=value ...]      run the pipeline (reusing every cached stage)
    kept run --stage NAME                             run one stage (and missing parents); reuses it if cached
    kept run --stage NAME --force NAME                recompute that one stage on its cached parents
    kept run --until NAME                             run the stages NAME needs, then stop
    kept ablate NAME [--config FILE] [key=value ...]  run an ablation (stages, top_k, retrieval, encoder, backbones)
    kept plan [--config FILE] [key=value ...]         the keys every stage would have, and which are stored
    kept lineage STAGE [--config FILE] [key=value]    parent tree of the artifact the config plans for STAGE
    kept artifacts [--stage NAME]                     list the store
    kept show STAGE [--config FILE] [key=value]       the artifact the config plans (or STAGE/KEY); evaluate: its table
    kept verify [STAGE | STAGE/KEY]                   check every artifact folder (manifest, parents, key, file hashes)
    kept gc [--yes] [--config FILE] [key=value ...]   list (remove) leftovers, damaged copies, unreferenced artifacts
    kept config [--config FILE] [key=value ...]       print the resolved config (--digest D: find runs/artifacts)
    kept results [--config FILE] --out FILE           write the demo figures file from the planned evaluate artifact
    kept render-scene SCENE [--out FILE]              front-camera frames beside a bird's-eye view
    kept export-predictions [EVALUATE] --out FILE [--frame ego|lidar] [--method NAME]
                                                      one method's predictions as {sample_token: [[x, y] x 6]} JSON
    kept score FILE [--against EVALUATE] [--frame ego|lidar] [--label NAME]
                                                      score such a file with evaluate's protocols and sample set

``--store DIR`` goes before or after the subcommand.
"""

from __future__ import annotations

import argparse
import difflib
import json
import logging
import os
import re
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flows.console import say
from flows.prefect_env import configure_prefect_env, set_console_level
from kept_lib import KEPT_PIPELINE


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-c", action="append", default=[], metavar="FILE", help="YAML config (repeatable; later wins)")
    p.add_argument("--pipeline", default=KEPT_PIPELINE, metavar="MODULE:ATTR", help=argparse.SUPPRESS)
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. encoder.epochs=3")


STORE_HELP = "artifact store root (default: store.root of the config, else $KEPT_ARTIFACTS, else ./artifacts)"


def _kept_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("kept")
    except metadata.PackageNotFoundError:  # a checkout on PYTHONPATH, not installed
        return "unknown (not installed)"


def _accept_store_after_subcommand(sub: argparse._SubParsersAction) -> None:
    """``kept show evaluate --store DIR`` as well as ``kept --store DIR show evaluate``.

    SUPPRESS as the default: a subcommand that is not given ``--store`` leaves the top-level value alone. Both
    places append to lists of their own, so ``parse_cli`` can refuse two stores instead of keeping the last.
    """
    for p in sub.choices.values():
        p.add_argument("--store", dest="store_after", action="append", metavar="DIR", default=argparse.SUPPRESS,
                       help=STORE_HELP)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="kept", description="KEPT trajectory-prediction pipeline")
    ap.add_argument("--store", action="append", metavar="DIR", help=STORE_HELP)
    ap.add_argument("-v", "--verbose", action="store_true")
    ap.add_argument("--version", action="version", version=f"kept {_kept_version()}")
    sub = ap.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run the pipeline or one stage")
    _add_config_args(run)
    run.add_argument("--stage", metavar="NAME", help="run only this stage: reused if its artifact is stored (add "
                     "--force NAME to recompute it); parents reused, or computed if missing")
    run.add_argument("--until", metavar="NAME", help="run only the stages NAME needs, NAME included")
    run.add_argument("--force", action="append", default=[], metavar="STAGE", help="recompute STAGE even if cached (repeatable)")
    run.add_argument("--upstream", choices=["reuse", "compute"], default="compute",
                     help="with --stage: 'reuse' fails if an ancestor is not in the store")
    run.add_argument("--prefect", action="store_true",
                     help="run through Prefect even when every stage is cached (so its database records the run)")

    ab = sub.add_parser("ablate", help="run an ablation study (stages, top_k, retrieval, encoder, backbones)")
    ab.add_argument("ablation", choices=["stages", "top_k", "retrieval", "encoder", "backbones"])
    ab.add_argument("--backbone", action="append", default=[], metavar="DIR",
                    help="local model dir or 'tiny' (repeatable); replaces ablations.backbones")
    ab.add_argument("--strategy", action="append", default=[], metavar="NAME",
                    help="retrieval strategy (repeatable); replaces ablations.retrieval_strategies")
    _add_config_args(ab)

    pl = sub.add_parser("plan", help="show every stage's key and whether the store has it")
    pl.add_argument("--json", action="store_true", help="print the plan as JSON")
    _add_config_args(pl)

    cf = sub.add_parser("config", help="print the resolved config as YAML")
    cf.add_argument("--digest", metavar="D", help="instead: list the runs and artifacts whose config digest starts with D")
    _add_config_args(cf)

    target_help = ("a stage (the artifact the config and overrides plan for it), STAGE/KEY-prefix, or a stage "
                   "outside the pipeline (ablation: its newest artifact)")
    li = sub.add_parser("lineage", help="print the parent tree of the artifact the config plans for a stage")
    li.add_argument("target", metavar="STAGE_OR_ARTIFACT", help=target_help)
    li.add_argument("--json", action="store_true", help="print the artifact and its ancestors as JSON")
    _add_config_args(li)

    ar = sub.add_parser("artifacts", help="list the artifacts in the store")
    ar.add_argument("--stage")
    ar.add_argument("--json", action="store_true", help="print the list as JSON")

    sh = sub.add_parser("show", help="describe the artifact the config plans for a stage (evaluate: its table)")
    sh.add_argument("artifact", metavar="STAGE_OR_ARTIFACT", help=target_help)
    sh.add_argument("--json", action="store_true", help="print the manifest as JSON")
    _add_config_args(sh)

    re_ = sub.add_parser("results", help="write the results file (the figures the docs quote) from evaluate artifacts")
    re_.add_argument("--out", type=Path, metavar="FILE", help="results JSON to write (e.g. docs/results.json)")
    re_.add_argument("--spread-key", action="append", default=[], metavar="STAGE/KEY",
                     help="another evaluate artifact (e.g. a run with other seeds) for the run-to-run spread (repeatable)")
    re_.add_argument("--spread-run", action="append", default=[], metavar="'k=v k=v'",
                     help="overrides of another run whose planned evaluate artifact joins the spread (repeatable)")
    re_.add_argument("--seeds", metavar="S1,S2,...",
                     help="for the spread: the runs with every training seed (encoder, kb, vlm, stage_a/b/c, "
                          "baselines.mlp) set to each of these (their evaluate artifacts must be stored)")
    re_.add_argument("--from", dest="from_file", type=Path, metavar="FILE",
                     help="do not read the store: render the block from this results file")
    re_.add_argument("--readme", type=Path, metavar="FILE",
                     help="rewrite the <!-- results:begin/end --> block of this Markdown file from the results")
    _add_config_args(re_)

    rn = sub.add_parser("runs", help="the run history of the store, newest first (id, date, config digest, overrides, what it did)")
    rn.add_argument("--limit", type=int, default=20, metavar="N", help="show the newest N runs (0: all; default 20)")
    rn.add_argument("--json", action="store_true", help="print the run records as JSON")

    df = sub.add_parser("diff", help="two evaluate results side by side: their tables, the differences, the config diff")
    df.add_argument("a", metavar="A", help="an evaluate artifact (evaluate/KEY, a key prefix) or a run id (its evaluate)")
    df.add_argument("b", metavar="B", help="the other one")

    ve = sub.add_parser("verify", help="check every artifact folder: manifest, parents, key, file hashes")
    ve.add_argument("artifact", nargs="?", metavar="STAGE_OR_ARTIFACT", help="a stage (all its folders) or STAGE/KEY-prefix")
    ve.add_argument("--json", action="store_true", help="print each folder's verdict as JSON")

    gc = sub.add_parser("gc", help="list (with --yes: remove) build leftovers, damaged copies and unreferenced artifacts")
    _add_config_args(gc)
    gc.add_argument("--yes", action="store_true", help="remove what is listed (default: dry run)")
    gc.add_argument("--only-plan", action="store_true",
                    help="keep only what the current plan needs: artifacts of earlier runs (_runs/) become unreferenced")

    rs = sub.add_parser("render-scene", help="render a scene: CAM_FRONT frames beside a bird's-eye view")
    rs.add_argument("scene", help="scene name, e.g. scene-0003")
    rs.add_argument("--out", default=None, help="output .png (sheet) or .gif (animation)")
    rs.add_argument("--dataroot", help="nuScenes dataroot (default: the dataset artifact of the latest run)")
    rs.add_argument("--version", help="nuScenes version (with --dataroot)")
    rs.add_argument("--every", type=int, default=1, help="use every n-th keyframe")
    _add_export_score_parsers(sub)
    _accept_store_after_subcommand(sub)
    return ap


def _add_export_score_parsers(sub) -> None:
    ex = sub.add_parser("export-predictions", help="write one method's predictions as {sample_token: [[x, y] x 6]} JSON")
    ex.add_argument("evaluate", nargs="?", default="evaluate", metavar="EVALUATE",
                    help="the evaluate artifact whose subset and predictions to export (default: the one the config plans)")
    ex.add_argument("--out", required=True, metavar="FILE", help="output .json")
    ex.add_argument("--frame", choices=["ego", "lidar"], default="ego",
                    help="ego: x forward, y left (rear axle); lidar: t0 LIDAR_TOP frame, x right, y forward (UniAD/VAD)")
    ex.add_argument("--method", metavar="NAME", help="KEPT (default: the evaluate label) or a baseline name")
    _add_config_args(ex)

    sc = sub.add_parser("score", help="score a {sample_token: [[x, y] x 6]} JSON (or Parquet, another planner's "
                        "file) like evaluate")
    sc.add_argument("file", metavar="FILE", help="our JSON / Parquet, the KEPT authors' records, FSDrive-style "
                    "strings, or a {token: array (6, 2)} pickle (Agent-Driver, OpenDriveVLA; numpy and builtins only)")
    sc.add_argument("--against", default="evaluate", metavar="EVALUATE",
                    help="the evaluate artifact whose protocols and sample set to use (default: the one the config plans)")
    sc.add_argument("--frame", choices=["ego", "lidar"], default=None,
                    help="the file's frame (see export-predictions); default ego, refused if the file looks like lidar")
    sc.add_argument("--strict", action="store_true", help="fail (exit 2) if a sample-set token has no entry in the file")
    sc.add_argument("--label", default=None, metavar="NAME", help="row name in the table (default: the file name)")
    _add_config_args(sc)
    sv = sub.add_parser("server", help="a persistent local Prefect server that runs use (start | stop | status)")
    sv.add_argument("action", choices=["start", "stop", "status"])
    sv.add_argument("--port", type=int, default=None, help="the port of `start` (default 4242)")


def _store(args):
    from kept_lib.engine.store import ArtifactStore

    return ArtifactStore(args.store) if args.store else ArtifactStore()


def _load(args):
    """Definition, validated config and plan — before any Prefect start-up, so bad input fails fast."""
    from kept_lib.engine.dag import load_definition

    definition = load_definition(args.pipeline)
    files = definition.config_files(args.config)
    overrides = list(args.overrides)
    if args.store:
        overrides.append(f"store.root={args.store}")
    cfg = definition.load_config(files, overrides)
    return definition, files, overrides, cfg


def _export_store_root(cfg) -> None:
    """A ``store.root`` the config names becomes ``KEPT_ARTIFACTS`` for the flows this process starts."""
    from kept_lib.engine.store import configured_root

    if store_root := configured_root(cfg):
        os.environ["KEPT_ARTIFACTS"] = str(Path(store_root).expanduser().resolve())


def _preflight(cfg, the_plan) -> None:
    """Checks of inputs outside the store, so a wrong path fails before an hour of upstream stages. Every
    check runs, and one error names every problem (a wrong dataroot and a wrong model folder at once)."""
    from kept_lib.engine.stage_api import StageInputError

    checks = []  # each raises StageInputError naming what is wrong
    vlm = getattr(cfg, "vlm", None)
    if vlm is not None and "backbone" in the_plan and vlm.model != "tiny":
        from kept_lib.vlm.backbone import require_supported_model

        checks.append(lambda: require_supported_model(Path(vlm.model).expanduser()))  # the path or the model type
    dataset = getattr(cfg, "dataset", None)
    if dataset is not None and getattr(dataset, "source", None) == "nuscenes" and "dataset" in the_plan:
        from kept_lib.dataset.dataroot import check_nuscenes_paths

        checks.append(lambda: check_nuscenes_paths(Path(dataset.dataroot).expanduser(), dataset.version))  # every missing path
    problems = []
    for check in checks:
        try:
            check()
        except StageInputError as e:
            problems.append(str(e))
    if problems:
        raise StageInputError("; ".join(problems))


class UsageError(Exception):
    """A request that cannot be run as asked: ``kept: <message>``, exit 2, nothing started."""


def _plan_run(args, definition, cfg):
    """The plan of ``kept run``, after refusing what it cannot honour (UsageError / StoreError, exit 2): an
    unknown ``--stage`` / ``--until`` / ``--force`` name, a disabled ``--stage`` or ``--until`` target, a
    stage needing a disabled one, a store path that is a file, ``--upstream reuse`` with ancestors missing."""
    from kept_lib.engine.dag import plan
    from kept_lib.engine.store import ArtifactStore

    if args.stage and args.until:
        raise UsageError(f"--stage {args.stage} and --until {args.until} contradict each other: --stage runs that one "
                         "stage (and any missing parent), --until every stage up to one; give one of them")
    names = definition.graph.names
    for flag, name in [("--stage", args.stage), ("--until", args.until), *(("--force", f) for f in args.force)]:
        if name and name not in names:
            close = difflib.get_close_matches(name, names, n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise UsageError(f"{flag} names unknown stage {name!r}{hint}; stages: {', '.join(names)}")
    target = args.stage or args.until
    if target and not definition.graph.spec(target).enabled(cfg):
        raise UsageError(f"{'--stage' if args.stage else '--until'} {target}: the stage is switched off in this "
                         "configuration, so there is nothing to run (switch it on, or name an enabled stage)")
    try:
        the_plan = plan(definition.graph, cfg, until=target)  # validates the DAG for this config
    except ValueError as e:
        raise UsageError(str(e)) from None
    store = ArtifactStore.for_config(cfg)
    store.require_folder()
    if args.stage and args.upstream == "reuse" and (missing := the_plan.missing_ancestors(store, args.stage)):
        raise UsageError(f"--upstream reuse: stage {args.stage} needs {missing}, not in the store {store.root}; "
                         "run without --upstream reuse to compute them")
    return the_plan


def _apply_numerics(cfg) -> None:
    """``run.numerics`` before any stage loads torch or numpy (kept_lib/engine/numerics.py); inherited by every
    process the run starts (Prefect's server, Dask and pool workers)."""
    from kept_lib.engine.numerics import apply_numerics

    mode = getattr(getattr(cfg, "run", None), "numerics", "native")
    if loaded := apply_numerics(mode):  # only an in-process call (tests) gets here with them loaded
        say(f"kept: run.numerics={mode}: {', '.join(loaded)} loaded before it was set, so this process keeps "
            "the kernels they chose")


def cmd_run(args) -> int:
    definition, files, overrides, cfg = _load(args)
    _apply_numerics(cfg)
    the_plan = _plan_run(args, definition, cfg)
    _preflight(cfg, the_plan)
    _export_store_root(cfg)
    started = time.perf_counter()
    from flows.prefect_api import api_down_message, configured_prefect_api, prefect_api_answers

    api = configured_prefect_api()  # a server of the user's that is down: Prefect would fail in a long traceback
    api_down = api is not None and not prefect_api_answers(api[0])
    if api_down and args.prefect:
        raise UsageError(f"--prefect: {api_down_message(*api)}")
    say(f"kept: {len(the_plan.stages)} stages planned ({', '.join(the_plan.names)})")
    result = None
    if not args.prefect and not (api is not None and not api_down):  # a server that answers records every run
        result = _run_if_stored(args, cfg, the_plan, files, overrides)
    if api_down:
        if result is None:  # something to compute (or --force): that needs Prefect, and so its server
            raise UsageError(api_down_message(*api))
        say(f"kept: the Prefect server at {api[0]} does not answer; every stage is stored, so this run is "
            f"recorded in the store's _runs/ only")
    if result is None:
        result = _run_flow(args, cfg, files, overrides)
    _print_outcome(result, time.perf_counter() - started)
    return 0


def _run_if_stored(args, cfg, the_plan, files: list[str], overrides: list[str]) -> dict | None:
    """The run, without Prefect, if nothing is forced and every planned stage is whole in the store (the
    executor's ``stored_plan``); else None (something to compute: a Prefect flow's job). Starting Prefect
    would cost a new process 2 s of imports and 4-8 s of temporary server start and stop for nothing to
    orchestrate; the record and the stage lines are the executor's, as in a flow."""
    from kept_lib.engine.execute import LocalBackend, execute, new_record, stored_plan
    from kept_lib.engine.store import ArtifactStore

    store = ArtifactStore.for_config(cfg)
    if (stored := stored_plan(the_plan, store, args.force)) is None:
        return None
    record = new_record(store, cfg, f"stage {args.stage}" if args.stage else "kept-pipeline", files, overrides)
    # one write of the record: a run that computes nothing cannot be interrupted half-way
    return execute(the_plan, store, LocalBackend(store, cfg, stored=stored), record=record, save_each_stage=False)


def _run_flow(args, cfg, files: list[str], overrides: list[str]) -> dict:
    """Run the pipeline (or one stage) as a Prefect flow; the flows' result dict."""
    from flows.runner import with_task_runner

    set_console_level(args.verbose)
    if args.stage and args.pipeline == KEPT_PIPELINE:
        from flows.single_stage import STAGE_FLOWS

        return with_task_runner(STAGE_FLOWS[args.stage], cfg)(files, overrides, force=args.stage in args.force, upstream=args.upstream)
    if args.stage:
        from flows.single_stage import run_single_stage
        from prefect import flow

        single = with_task_runner(flow(run_single_stage, name=f"kept-{args.stage.replace('_', '-')}", log_prints=True,
                                       persist_result=False), cfg)
        return single(args.pipeline, args.stage, files, overrides, force=args.stage in args.force, upstream=args.upstream)
    from flows.pipeline import kept_pipeline

    return with_task_runner(kept_pipeline, cfg)(files, overrides, args.force, args.until, pipeline=args.pipeline)


def _print_outcome(result: dict, elapsed: float) -> None:
    """After the stage lines: the run, the last stage's headline numbers, and (last, on stdout) its result."""
    from flows.console import headline, result_path, status_counts
    from kept_lib.engine.store import ArtifactStore

    stages = result["stages"]
    say(f"run {result['run_id']}: {status_counts(stages)} in {elapsed:.1f} s")
    if not stages:
        return
    last = list(stages.values())[-1]
    view = ArtifactStore(result["store_root"]).view(last["stage"], last["key"])
    if numbers := headline(view.summary):
        say(f"{last['stage']}: {numbers}")
    print(result_path(view.path, view.manifest.get("files", {})), flush=True)


def cmd_ablate(args) -> int:
    from kept_lib.ablations import ablation_variants

    # The flags are overrides of the config's lists (JSON is YAML, so any path stays one string).
    if args.backbone:
        args.overrides.append(f"ablations.backbones={json.dumps(args.backbone)}")
    if args.strategy:
        args.overrides.append(f"ablations.retrieval_strategies={json.dumps(args.strategy)}")
    definition, files, overrides, cfg = _load(args)
    _apply_numerics(cfg)
    for variant in ablation_variants(args.ablation, cfg):  # every variant validates, and its inputs exist, up front
        variant_cfg = definition.load_config(files, [*overrides, *variant.overrides])
        # the stages it runs (each variant's flow plans its keys; hashing the code here would cost ~1 s each)
        _preflight(variant_cfg, [s.name for s in definition.graph.stages if s.enabled(variant_cfg)])
    _export_store_root(cfg)
    from flows.prefect_api import api_down_message, configured_prefect_api, prefect_api_answers

    if (api := configured_prefect_api()) is not None and not prefect_api_answers(api[0]):
        raise UsageError(api_down_message(*api))  # an ablation always runs through Prefect
    from flows.ablations import ablation_flow

    set_console_level(args.verbose)
    say(f"kept: ablation {args.ablation}, one line per variant")
    result = ablation_flow(args.ablation, args.config, overrides)
    table = Path(result["artifact"]) / "table.md"
    print(table.read_text(), end="", flush=True)
    print(table, flush=True)  # last line: where the table is (the ablation artifact)
    return 0


def cmd_plan(args) -> int:
    from kept_lib.engine.lineage import config_digest
    from kept_lib.engine.dag import plan
    from kept_lib.engine.store import ArtifactStore

    definition, _, _, cfg = _load(args)
    store = ArtifactStore.for_config(cfg)
    the_plan = plan(definition.graph, cfg)
    stages = []
    for s in the_plan.stages:
        damage = store.check(s.name, s.key)
        state = "stored" if damage is None else ("to compute" if damage.reason == "missing" else f"damaged: {damage.reason}")
        stages.append({"stage": s.name, "key": s.key, "code_version": s.code_version, "state": state,
                       "parents": list(s.parents)})
    skipped = [n for n in definition.graph.names if n not in the_plan]
    digest12, new_store = config_digest(cfg.model_dump(mode="json")), _new_store_note(store, cfg)
    if args.json:
        _print_json({"config_digest": digest12, "config_files": list(args.config), "overrides": list(args.overrides),
                     "store": str(store.root), "store_is_new": new_store is not None, "stages": stages,
                     "switched_off": skipped})
        return 0
    print(_table(["stage", "key", "code", "in store", "parents"],
                 [[r["stage"], r["key"][:12], r["code_version"][:8], r["state"], ", ".join(r["parents"]) or "-"]
                  for r in stages]))
    if skipped:
        print(f"(switched off: {', '.join(skipped)})")
    print(f"config digest {digest12}{_overrides_note(args)}; store {store.root}\n"
          "in store: 'stored' = a whole artifact with this key exists (a run reuses it), 'to compute' = it does "
          "not, 'damaged' = it exists but is not whole (a run recomputes it)")
    if new_store:
        say(f"kept: {new_store}")
    return 0


def _new_store_note(store, cfg) -> str | None:
    """A line for a store with no artifact yet (``kept plan`` in another folder plans against a new
    ./artifacts there): where it is and why that one; None for a store that holds artifacts."""
    if store.root.is_dir() and next(iter(store.artifact_folders()), None) is not None:
        return None
    state = "does not exist yet" if not store.root.exists() else "holds no artifact yet"
    return (f"the store {store.root} {state}, so every stage is 'to compute' ({_effective_store_note(cfg)}); "
            "give --store DIR or set KEPT_ARTIFACTS to plan against an existing store")


def _print_json(obj: Any) -> None:
    """``--json`` output: one document on stdout, keys sorted (stable for diffs and scripts)."""
    print(json.dumps(obj, indent=2, sort_keys=True, default=str))


def _table(header: list[str], rows: list[list[str]]) -> str:
    """Plain-text columns with a header row (no trailing blanks)."""
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    return "\n".join("  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip() for r in [header, *rows])


def _overrides_note(args) -> str:
    """`` (configs/x.yaml; overrides a=1 b=2)``: where a config came from, for output that names its digest."""
    files = ", ".join(args.config) or "default config"
    return f" ({files}; overrides {' '.join(args.overrides) if args.overrides else 'none'})"


def _effective_store_note(cfg) -> str:
    """Where the store of ``cfg`` really is and why (``store.root`` null means the default, not "no store")."""
    from kept_lib.engine.store import STORE_ENV, ArtifactStore, configured_root

    root = ArtifactStore.for_config(cfg).root
    why = "--store or store.root" if configured_root(cfg) else (f"${STORE_ENV}" if os.environ.get(STORE_ENV) else "default ./artifacts")
    return f"effective root: {root} (from {why})"


def cmd_config(args) -> int:
    from kept_lib.engine.config_loading import dump_yaml
    from kept_lib.engine.lineage import config_digest

    if args.digest:
        return _lookup_digest(args)
    _, _, _, cfg = _load(args)
    text = dump_yaml(cfg)
    # The YAML stays a valid config (`kept config > my.yaml; kept run -c my.yaml`): the effective root is a comment.
    text = re.sub(r"^(store:\n  root: .*)$", lambda m: f"{m.group(1)}  # {_effective_store_note(cfg)}", text,
                  count=1, flags=re.M)
    print(f"# config digest {config_digest(cfg.model_dump(mode='json'))}{_overrides_note(args)}")
    print(text, end="")
    return 0


def _lookup_digest(args) -> int:
    """``kept config --digest D``: the runs (whole-config digest) and artifacts (section digest) that match."""
    from kept_lib.engine.lineage import artifact_config_digest, find_config_digest
    from kept_lib.engine.store import ArtifactStore

    _, _, _, cfg = _load(args)
    store = ArtifactStore.for_config(cfg)
    runs, manifests = find_config_digest(store, args.digest)
    if not runs and not manifests:
        print(f"kept: no run or artifact in {store.root} has a config digest starting with {args.digest!r}",
              file=sys.stderr)
        return 2
    if runs:
        print(f"runs with config digest {args.digest}* (the whole config; `kept show`/`plan` print it):")
        print(_table(["run", "config digest", "started", "status", "command"],
                     [[r.get("run_id", "?"), r.get("config_digest", "?"), str(r.get("started", ""))[:19],
                       r.get("status", "?"), r.get("command", "")] for r in runs]))
    if manifests:
        print(f"artifacts with config digest {args.digest}* (their own config sections; `kept lineage` prints it):")
        print(_table(["stage", "key", "config digest", "created", "sections"],
                     [[m["stage"], m["key"][:12], artifact_config_digest(m), str(m.get("created", ""))[:19],
                       ", ".join(m.get("config", {}))] for m in manifests]))
        if len(manifests) == 1:
            print(json.dumps(manifests[0].get("config", {}), indent=2, sort_keys=True))
    return 0


@dataclass(frozen=True)
class _Target:
    """The artifact a ``show`` / ``lineage`` target names, and how it was chosen (for the output's header)."""

    store: Any  # ArtifactStore
    stage: str
    key: str
    origin: str  # "planned by config digest ... (files; overrides ...)", "named by address", ...


def _resolve_planned(args, target: str) -> _Target:
    """A pipeline stage -> the artifact the config (+ overrides) plans; ``STAGE/KEY`` or a key prefix -> that
    artifact; a stage outside the pipeline (``ablation``) -> its newest artifact. Never the last run's variant."""
    from kept_lib.engine.lineage import config_digest, resolve_target
    from kept_lib.engine.dag import plan
    from kept_lib.engine.store import ArtifactStore, StoreError

    definition, _, _, cfg = _load(args)
    store = ArtifactStore.for_config(cfg)
    if "/" not in target and target in definition.graph.names:
        the_plan = plan(definition.graph, cfg, until=target)
        planned = the_plan.get(target)
        digest12 = config_digest(cfg.model_dump(mode="json"))
        if planned is None:
            raise StoreError(f"stage {target!r} is switched off by this config (config digest {digest12}); "
                             "name an artifact as STAGE/KEY instead")
        if store.check(target, planned.key) is not None:
            raise StoreError(f"{target}/{planned.key[:12]}, the artifact config digest {digest12}{_overrides_note(args)} "
                             f"plans, is not in the store {store.root}; `kept run --until {target}` with the same "
                             f"config computes it, `kept artifacts --stage {target}` lists the stored ones")
        return _Target(store, target, planned.key, f"planned by config digest {digest12}{_overrides_note(args)}")
    if "/" not in target and not any(m["stage"] == target for m in store.iter_manifests()):
        if not re.fullmatch(r"[0-9a-f]{4,64}", target):
            raise StoreError(f"unknown stage {target!r}: the pipeline's stages are {', '.join(definition.graph.names)}"
                             f" (or give STAGE/KEY, or a key prefix)")
        view = store.resolve(target)
        return _Target(store, view.stage, view.key, "named by key")
    if "/" in target:
        view = store.resolve(target)
        return _Target(store, view.stage, view.key, "named by address")
    stage, key = resolve_target(store, target)  # an artifact stage outside the pipeline graph, e.g. ablation
    return _Target(store, stage, key, f"the newest {stage} artifact in the store (no pipeline stage plans it)")


def cmd_lineage(args) -> int:
    from kept_lib.engine.lineage import latest_run, lineage_tree, status_legend

    t = _resolve_planned(args, args.target)
    if args.json:
        from kept_lib.engine.lineage import lineage_nodes

        _print_json({"artifact": f"{t.stage}/{t.key}", "origin": t.origin, "nodes": lineage_nodes(t.store, t.stage, t.key)})
        return 0
    print(lineage_tree(t.store, t.stage, t.key))
    print(f"\n{t.stage}/{t.key[:12]}: {t.origin}\ncolumns: stage, key, config digest of the artifact's own config "
          f"sections (`kept config --digest D`), code version, created, last-run status\n"
          f"{status_legend(latest_run(t.store), 'not in last run')}")
    return 0


def cmd_artifacts(args) -> int:
    from kept_lib.engine.lineage import latest_run, run_statuses, status_legend

    store = _store(args)
    run = latest_run(store)
    statuses = run_statuses(run)
    rows = [m for m in store.iter_manifests() if not args.stage or m["stage"] == args.stage]
    if args.json:
        _print_json({"store": str(store.root), "last_run": (run or {}).get("run_id"), "artifacts": [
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
    print(_table(["stage", "key", "created", "size", "compute time", "last run"], table))
    print(f"\n{len(rows)} artifacts in {store.root}\n{status_legend(run, '-')}")
    return 0


def cmd_show(args) -> int:
    from kept_lib.engine.lineage import describe_artifact, training_curves
    from kept_lib.engine.run_history import provenance_facts, provenance_lines

    t = _resolve_planned(args, args.artifact)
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

    quoted, docs = None, Path(__file__).resolve().parents[1] / "docs" / "results.json"
    try:
        if docs.is_file() and docs.stat().st_size < 4_000_000:  # the checkout's own file, read bounded anyway
            quoted = json.loads(docs.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        quoted = None
    env = (manifest or {}).get("environment")
    return numerics_lines(env.get("numerics") if isinstance(env, dict) else None, quoted)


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
def _show_evaluate(t: _Target, manifest: dict, made_by: list[str]) -> int:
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


def cmd_results(args) -> int:
    """``kept results``: the results file from the planned evaluate artifact (+ spread runs), and the README block."""
    import shlex

    from kept_lib.engine.lineage import config_digest
    from kept_lib.results import build_results, read_results, render_block, replace_block, seed_overrides, write_results
    from kept_lib.engine.store import StoreError

    if args.from_file:
        results = read_results(args.from_file)
    else:
        if not args.out:
            raise StoreError("results: give --out FILE (e.g. docs/results.json), or --from FILE --readme README.md")
        main_target = _resolve_planned(args, "evaluate")
        _, files, _, cfg = _load(args)
        spread = []
        for address in args.spread_key:
            view = main_target.store.resolve(address if "/" in address else f"evaluate/{address}")
            if view.stage != "evaluate":
                raise StoreError(f"--spread-key {address}: {view.stage}/{view.key[:12]} is not an evaluate artifact")
            spread.append((view.key, f"--spread-key {address}"))
        runs = [(shlex.split(extra), f"--spread-run {extra!r}") for extra in args.spread_run]
        for seed in _seed_list(args.seeds):
            runs.append((seed_overrides(seed), f"--seeds: {' '.join(seed_overrides(seed))}"))
        for extra, how in runs:
            variant = argparse.Namespace(**{**vars(args), "overrides": [*args.overrides, *extra]})
            spread.append((_resolve_planned(variant, "evaluate").key, how))
        results = build_results(main_target.store, main_target.key, config_digest=config_digest(cfg.model_dump(mode="json")),
                                config_files=list(args.config), overrides=list(args.overrides), spread=spread,
                                command=" ".join(["kept results", *sys.argv[2:]]) if sys.argv[1:2] == ["results"] else "kept results")
        print(write_results(args.out, results))
        report = main_target.store.path_for("evaluate", main_target.key) / "report.html"
        print(f"report of the quoted run: {report} ({_screenshot_hint(args.out, report)})")
    source = str(args.from_file or args.out)  # the block names the file it comes from, as the user named it
    if args.readme:
        block = render_block(results, source=source)
        args.readme.write_text(replace_block(args.readme.read_text(encoding="utf-8"), block, str(args.readme)), encoding="utf-8")
        print(f"{args.readme}: results block rewritten from {source}")
    elif args.from_file:
        print(render_block(results, source=source))
    return 0


def _screenshot_hint(results_file: Path, report: Path) -> str:
    """The screenshot command for a results file: the docs' own picture only when the file is the docs'
    (docs/results.json of this checkout); any other results file gets a report.png beside it."""
    script = Path(__file__).resolve().parents[1] / "bench" / "screenshot_report.py"
    docs = script.parents[1] / "docs"
    picture = docs / "images" / "report.png" if results_file.resolve().parent == docs else results_file.resolve().with_name("report.png")
    return f"a screenshot: python {script} --report {report} --out {picture}"


def _seed_list(text: str | None) -> list[int]:
    from kept_lib.engine.config_loading import ConfigError

    if not text:
        return []
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ConfigError(f"--seeds takes comma-separated integers, e.g. 1,2,3 (got {text!r})") from None


def cmd_runs(args) -> int:
    """``kept runs``: the store's run records (``_runs/``), newest first."""
    from kept_lib.engine.lineage import machine_text
    from kept_lib.engine.run_history import run_did, runs_newest_first

    store = _store(args)
    runs = runs_newest_first(store)
    shown = runs[: args.limit] if args.limit > 0 else runs
    if args.json:
        _print_json({"store": str(store.root), "n_runs": len(runs), "runs": shown})
        return 0
    if not runs:
        print(f"(no run recorded in {store.root / '_runs'})")
        return 0
    print(_table(["run", "started (UTC)", "config digest", "overrides", "what it did"],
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

    store = _store(args)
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
        print(_table(["method", *columns, "n_samples"], rows))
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


def cmd_verify(args) -> int:
    store = _store(args)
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
        _print_json({"store": str(store.root), "checked": len(folders), "damaged": bad, "folders": verdicts})
    print(f"{len(folders)} artifact folder(s) checked, {bad} damaged" if folders else f"(no artifacts in {store.root})",
          file=sys.stderr)
    return 1 if bad else 0


def cmd_gc(args) -> int:
    from kept_lib.engine.garbage import find_garbage, in_use, remove
    from kept_lib.engine.dag import plan
    from kept_lib.engine.store import ArtifactStore

    definition, _, _, cfg = _load(args)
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


def cmd_render_scene(args) -> int:
    from kept_lib.synthetic.view import render_scene_preview

    if args.dataroot:
        dataroot, version = Path(args.dataroot), args.version or "v1.0-mini"
    else:
        from kept_lib.dataset import get_dataroot
        from kept_lib.engine.lineage import resolve_target

        store = _store(args)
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


def _evaluate_artifact(args, target: str):
    """The evaluate artifact ``target`` names: ``evaluate`` is the one the config (+ overrides) plans, as for
    show and lineage; ``STAGE/KEY`` or a key prefix names one directly."""
    from kept_lib.evaluation.export import evaluate_parents

    if "=" in target:  # `kept export-predictions predict.top_k=2 --out f.json`: an override, not an artifact
        args.overrides, target = [target, *args.overrides], "evaluate"
    t = _resolve_planned(args, target)
    if t.stage != "evaluate":
        raise UsageError(f"{target!r} is a {t.stage} artifact; name an evaluate artifact")
    view = t.store.view(t.stage, t.key)
    return view, evaluate_parents(t.store, view)


def cmd_export_predictions(args) -> int:
    from kept_lib.evaluation.export import export_predictions, write_prediction_file

    view, parents = _evaluate_artifact(args, args.evaluate)
    obj, info = export_predictions(view, parents, args.method, args.frame)
    path = write_prediction_file(obj, Path(args.out))
    omitted = ", ".join(f"{k} {v}" for k, v in info["omitted_by_reason"].items())
    print(f"kept: wrote {info['n_written']} {info['method']} predictions of subset {info['subset']} "
          f"({info['frame']} frame) to {path}" + (f"; {info['n_omitted']} failures left out ({omitted})" if omitted else ""),
          file=sys.stderr)
    return 0


#: What `kept score` says under a LiDAR-frame table: why its collision can differ from evaluate's.
LIDAR_SCORE_NOTE = ("LiDAR frame: the file's points are converted with each sample's LIDAR_TOP calibration and a "
                    "heading from its chords (docs/evaluation.md, Frames). L2 of an exported-then-scored KEPT "
                    "file equals evaluate's to rounding; a grid collision rate can differ by a few tenths of a "
                    "point, because KEPT writes one decimal, so many waypoints sit exactly on a 0.5 m cell "
                    "boundary, where the conversion's 1e-15 m rounding moves them into the neighbouring cell.")

SCORE_FORMATS = {"kept": "{token: [[x, y] x 6]} JSON", "parquet": "Parquet", "kept_authors": "the KEPT authors' "
                 "predict_traj records", "fsdrive": "FSDrive-style strings", "pickle": "a {token: array} pickle"}


def cmd_score(args) -> int:
    import numpy as np

    from kept_lib.evaluation.export import check_entry, read_planner_predictions, score_predictions
    from kept_lib.evaluation.planner_files import guess_frame
    from kept_lib.evaluation.tables import table_markdown

    predictions, fmt = read_planner_predictions(Path(args.file))  # a malformed file fails before the store is read
    view, parents = _evaluate_artifact(args, args.against)
    frame = args.frame or "ego"
    well_formed = [t for t in (check_entry(e, np.inf)[0] for e in predictions.values()) if t is not None]
    looks, ax, ay = guess_frame(np.asarray(well_formed).reshape(-1, 6, 2))
    axes = f"median |x| {ax:.1f} m, |y| {ay:.1f} m at 3 s"
    if looks is not None and looks != frame:
        described = "the LiDAR frame (x right, y forward)" if looks == "lidar" else "the ego frame (x forward, y left)"
        if args.frame is None:  # the default, not the user's choice: do not score it silently in the wrong frame
            raise UsageError(f"{args.file} looks like {described}: {axes}; give --frame {looks} to score it so, "
                             f"or --frame {frame} to score it as the {frame} frame anyway")
        say(f"kept: warning: {args.file} looks like {described} ({axes}), scored as --frame {frame} as asked")
    label = args.label or Path(args.file).stem
    table, info = score_predictions(view, parents, predictions, frame=frame, label=label, where=args.file)
    missing = [f["sample_token"] for f in info["failures"] if f["reason"] == "not_predicted"]
    if args.strict and missing:
        raise UsageError(f"--strict: {len(missing)} of the {info['n_sample_set']} sample-set tokens have no entry in "
                         f"{args.file} (first: {missing[0]}); without --strict they are scored as failures")
    print(f"Scored {args.file} ({SCORE_FORMATS.get(fmt, fmt)}, {frame} frame) against {info['evaluate']}: "
          f"{info['n_evaluated']} of {info['n_sample_set']} sample-set clips; {info['n_ignored_tokens']} tokens outside "
          f"the sample set ignored.\n")
    print(table_markdown(table), end="")  # its lines under the table say how many failed and how they were scored
    if frame == "lidar":
        print(f"\n{LIDAR_SCORE_NOTE}")
    return 0


def cmd_server(args) -> int:
    """``kept server start | stop | status`` (flows/server.py)."""
    from flows import server

    if args.action == "start":
        try:
            url, what = server.start(args.port or server.DEFAULT_PORT)
        except RuntimeError as e:
            raise UsageError(str(e)) from None
        print(f"kept server {what}: {url} (home {server.server_home()}); runs use it until `kept server stop`")
    elif args.action == "stop":
        print("kept server stopped" if server.stop() else "kept server: none was running")
    else:
        st = server.status()
        state = ("running, answering" if st["healthy"] else "running, not answering yet") if st["running"] else "not running"
        print(f"kept server {state}: {st['url'] or '-'} (pid {st['pid'] or '-'}, home {st['home']})")
        if os.environ.get("PREFECT_API_URL") and st["running"] and os.environ["PREFECT_API_URL"] != st["url"]:
            print(f"note: PREFECT_API_URL={os.environ['PREFECT_API_URL']} is set, so runs use that server instead")
    return 0


COMMANDS = {
    "run": cmd_run,
    "ablate": cmd_ablate,
    "plan": cmd_plan,
    "config": cmd_config,
    "lineage": cmd_lineage,
    "artifacts": cmd_artifacts,
    "show": cmd_show,
    "verify": cmd_verify,
    "gc": cmd_gc,
    "render-scene": cmd_render_scene,
    "export-predictions": cmd_export_predictions,
    "score": cmd_score,
    "results": cmd_results,
    "runs": cmd_runs,
    "diff": cmd_diff,
    "server": cmd_server,
}


_OVERRIDE = re.compile(r"[A-Za-z_][\w-]*(\.[\w-]+)*=")


def parse_cli(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line, with ``key=value`` overrides taken wherever they stand.

    argparse fills a subcommand's trailing positional list once, right after the positionals before it, so
    in ``kept ablate top_k --config F predict.subset=val`` the override after the option would be an
    "unrecognized argument"; such tokens are added to the overrides instead. Anything else unknown is an error.
    """
    parser = _parser()
    args, extra = parser.parse_known_args(argv)
    stores = [*(args.store or []), *vars(args).pop("store_after", [])]
    if len(stores) > 1:  # argparse would keep the last one silently
        parser.error(f"--store is given {len(stores)} times ({', '.join(stores)}); give the store once")
    args.store = stores[0] if stores else None
    if extra:
        unknown = [t for t in extra if not (hasattr(args, "overrides") and _OVERRIDE.match(t))]
        if unknown:
            parser.error(f"unrecognized arguments: {' '.join(unknown)}")
        args.overrides = [*args.overrides, *extra]
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_cli(argv)
    if args.command in ("run", "ablate") and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        # Every rank would start its own Prefect run and block on the store's lock for the same key.
        print(f"kept: {args.command} under torchrun / accelerate launch (WORLD_SIZE={os.environ['WORLD_SIZE']}) "
              "would run one pipeline per rank; train data-parallel with `torchrun --nproc_per_node N -m "
              "flows.finetune_launch --stage NAME ...` (docs/finetune.md, Multi-GPU)", file=sys.stderr)
        return 2
    # INFO, -v or not: -v shows kept's and Prefect's INFO lines, never a library's DEBUG chatter (websockets,
    # graphviz, filelock: 260 lines for a 3-epoch smoke encoder)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    set_console_level(args.verbose)  # quiet unless -v: flows/console.py prints the run's own lines
    from kept_lib.engine.progress import set_console_lines

    set_console_lines(not args.verbose)  # the quiet console still shows a long stage's progress lines
    for noisy in ("httpx", "httpcore", "urllib3"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    if args.store:
        os.environ["KEPT_ARTIFACTS"] = str(Path(args.store).expanduser().resolve())
    configure_prefect_env(verbose=args.verbose)
    from kept_lib.engine.config_loading import ConfigError
    from kept_lib.engine.stage_api import StageInputError
    from kept_lib.engine.dag import DagError
    from kept_lib.engine.key_locks import interrupt_lock_waits_on_signals
    from kept_lib.engine.store import StoreError

    program = argv is None and args.command in ("run", "ablate")  # a program, not an in-process call
    if program:
        from flows.reaper import start_reaper
        from flows.shutdown import exit_on_sigterm

        start_reaper()  # no child (Prefect's server, pool workers) outlives this process, even a kill -9
        exit_on_sigterm()  # SIGTERM raises Terminated in the main thread ...
    interrupt_lock_waits_on_signals()  # ... after ending any wait for another process's store lock
    rc = 1
    try:
        rc = COMMANDS[args.command](args)
        sys.stdout.flush()  # a reader gone early (`kept config | head`) shows here, not at exit
        return rc
    except BrokenPipeError:
        _discard_closed_pipe_output()
        rc = 0  # like a Unix tool under `| head`: the reader has what it wanted; no traceback
        return rc
    except (ConfigError, DagError, StoreError, StageInputError, UsageError) as e:
        print(f"kept: {bounded_message(e)}", file=sys.stderr)
        rc = 2
        return rc
    except BaseException as e:
        if (signum := _interrupting_signal(e)) is None:
            raise
        print(f"kept: {args.command} interrupted by {signal.Signals(signum).name}; every finished stage is kept "
              "in the store and a rerun continues from there", file=sys.stderr)
        rc = 128 + signum
        return rc
    finally:
        if program:
            from flows.shutdown import EXIT_GRACE_S, exit_within

            exit_within(EXIT_GRACE_S, rc)


def _discard_closed_pipe_output() -> None:
    """Point stdout and stderr at /dev/null: what is still buffered for a closed pipe would otherwise raise
    again when the interpreter flushes it at exit ("Exception ignored ... BrokenPipeError", exit 120)."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    for stream in (sys.stdout, sys.stderr):
        try:
            os.dup2(devnull, stream.fileno())
        except (OSError, ValueError):  # a stream without a file descriptor (an in-process caller's buffer)
            pass
    os.close(devnull)


#: The most an error message prints, whatever a hostile input put in it: lines, and characters per line.
MAX_MESSAGE_LINES, MAX_MESSAGE_LINE_CHARS = 12, 2_000


def bounded_message(e: BaseException) -> str:
    """``str(e)`` cut to ``MAX_MESSAGE_LINES`` lines of ``MAX_MESSAGE_LINE_CHARS`` characters (a message that
    quotes a value from a store, a dataroot or a config never prints it whole)."""
    lines = str(e).splitlines() or [""]
    cut = [ln if len(ln) <= MAX_MESSAGE_LINE_CHARS else f"{ln[:MAX_MESSAGE_LINE_CHARS]}... ({len(ln)} characters)"
           for ln in lines[:MAX_MESSAGE_LINES]]
    if len(lines) > MAX_MESSAGE_LINES:
        cut.append(f"  ... and {len(lines) - MAX_MESSAGE_LINES} more lines")
    return "\n".join(cut)


def _interrupting_signal(e: BaseException) -> int | None:
    """The signal behind ``e``: Ctrl-C, a SIGTERM (flows/shutdown.py), or Prefect's TerminationSignal, found
    anywhere in its chain: a signal that lands inside an import reaches us wrapped (a SIGTERM during
    ``import torch`` is torch's ``RuntimeError: Error calling __set_name__``, caused by ``Terminated``)."""
    from flows.shutdown import Terminated, received_signals

    seen: set[int] = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, KeyboardInterrupt):
            return signal.SIGINT
        if isinstance(e, Terminated):
            return e.signum
        if type(e).__name__ == "TerminationSignal":  # prefect.exceptions, not imported on the cached path
            return int(getattr(e, "signal", signal.SIGTERM))
        e = e.__cause__ or e.__context__
    return received_signals[-1] if received_signals else None  # the handler ran, its exception was swallowed


if __name__ == "__main__":
    sys.exit(main())

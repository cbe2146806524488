"""``kept run``, ``kept ablate``, ``kept plan`` and ``kept server``: planning a run, checking its inputs,
and running it (from the store when every stage is stored, else as a Prefect flow)."""

from __future__ import annotations

import difflib
import json
import os
import time
from pathlib import Path

from flows.commands.common import (UsageError, effective_store_note, load_definition_and_config, overrides_note,
                                   print_json, render_table)
from flows.prefect_env import set_console_level
from kept_lib import KEPT_PIPELINE
from kept_lib.engine.execute import say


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
    definition, files, overrides, cfg = load_definition_and_config(args)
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
    from flows.temporary_server import start_unless_configured

    server = start_unless_configured()  # before Prefect's import, which it overlaps (flows/temporary_server.py)
    from flows.runner import with_task_runner

    set_console_level(args.verbose)
    if server is not None:
        server.wait_until_up()
    if args.stage and args.pipeline == KEPT_PIPELINE:
        from flows.single_stage import single_stage_flow

        return with_task_runner(single_stage_flow(args.stage), cfg)(files, overrides, force=args.stage in args.force, upstream=args.upstream)
    if args.stage:
        from flows.single_stage import run_single_stage
        from flows.kept_flow import kept_flow

        single = with_task_runner(kept_flow(run_single_stage, name=f"kept-{args.stage.replace('_', '-')}", log_prints=True,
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
    definition, files, overrides, cfg = load_definition_and_config(args)
    _apply_numerics(cfg)
    for variant in ablation_variants(args.ablation, cfg):  # every variant validates, and its inputs exist, up front
        variant_cfg = definition.load_config(files, [*overrides, *variant.overrides])
        # the stages it runs (each variant's flow plans its keys; hashing the code here would cost ~1 s each)
        _preflight(variant_cfg, [s.name for s in definition.graph.stages if s.enabled(variant_cfg)])
    _export_store_root(cfg)
    from flows.prefect_api import api_down_message, configured_prefect_api, prefect_api_answers

    if (api := configured_prefect_api()) is not None and not prefect_api_answers(api[0]):
        raise UsageError(api_down_message(*api))  # an ablation always runs through Prefect
    from flows.temporary_server import start_unless_configured

    server = start_unless_configured()  # before Prefect's import, which it overlaps (flows/temporary_server.py)
    from flows.ablations import ablation_flow

    set_console_level(args.verbose)
    if server is not None:
        server.wait_until_up()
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

    definition, _, _, cfg = load_definition_and_config(args)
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
        print_json({"config_digest": digest12, "config_files": list(args.config), "overrides": list(args.overrides),
                     "store": str(store.root), "store_is_new": new_store is not None, "stages": stages,
                     "switched_off": skipped})
        return 0
    print(render_table(["stage", "key", "code", "in store", "parents"],
                 [[r["stage"], r["key"][:12], r["code_version"][:8], r["state"], ", ".join(r["parents"]) or "-"]
                  for r in stages]))
    if skipped:
        print(f"(switched off: {', '.join(skipped)})")
    print(f"config digest {digest12}{overrides_note(args)}; store {store.root}\n"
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
    return (f"the store {store.root} {state}, so every stage is 'to compute' ({effective_store_note(cfg)}); "
            "give --store DIR or set KEPT_ARTIFACTS to plan against an existing store")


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
        if st["running"]:
            warm = f"running (pid {st['warm_pid']})" if st["warm_pid"] else "not running (the next run starts it)"
            print(f"warm process: {warm}")
        if os.environ.get("PREFECT_API_URL") and st["running"] and os.environ["PREFECT_API_URL"] != st["url"]:
            print(f"note: PREFECT_API_URL={os.environ['PREFECT_API_URL']} is set, so runs use that server instead")
    return 0

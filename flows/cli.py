"""The ``kept`` command line.

    kept run [--config FILE ...] [key=value ...]      run the pipeline (reusing every cached stage)
    kept run --stage NAME [--force NAME]              rerun one stage on its cached parents
    kept run --until NAME                             run the stages NAME needs, then stop
    kept ablate NAME [--config FILE] [key=value ...]  run an ablation (stages, top_k, retrieval, encoder, backbones)
    kept plan [--config FILE] [key=value ...]         the keys every stage would have, and which are stored
    kept lineage STAGE_OR_ARTIFACT                    parent tree (stage, key, config digest, created, status)
    kept artifacts [--stage NAME]                     list the store
    kept show STAGE/KEY                               manifest and summary of one artifact
    kept verify [STAGE/KEY]                           re-hash artifact files against their manifests
    kept config [--config FILE] [key=value ...]       print the resolved config
    kept render-scene SCENE [--out FILE]              front-camera frames beside a bird's-eye view
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import signal
import sys
import time
from pathlib import Path

from flows.console import say
from flows.prefect_env import configure_prefect_env, set_console_level

KEPT_DEFINITION = "kept_lib.graph:KEPT"


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-c", action="append", default=[], metavar="FILE", help="YAML config (repeatable; later wins)")
    p.add_argument("--pipeline", default=KEPT_DEFINITION, metavar="MODULE:ATTR", help=argparse.SUPPRESS)
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. encoder.epochs=3")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="kept", description="KEPT trajectory-prediction pipeline")
    ap.add_argument("--store", metavar="DIR", help="artifact store root (default $KEPT_ARTIFACTS or ./artifacts)")
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run the pipeline or one stage")
    _add_config_args(run)
    run.add_argument("--stage", metavar="NAME", help="rerun this stage (ancestors reused, or computed if missing)")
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
    _add_config_args(pl)

    cf = sub.add_parser("config", help="print the resolved config as YAML")
    _add_config_args(cf)

    li = sub.add_parser("lineage", help="print the parent tree of an artifact or of a stage's latest artifact")
    li.add_argument("target", metavar="STAGE_OR_ARTIFACT")

    ar = sub.add_parser("artifacts", help="list the artifacts in the store")
    ar.add_argument("--stage")

    sh = sub.add_parser("show", help="print an artifact's manifest and summary")
    sh.add_argument("artifact", metavar="STAGE_OR_ARTIFACT", help="a stage (its latest artifact) or STAGE/KEY-prefix")

    ve = sub.add_parser("verify", help="re-hash artifact files against their manifests")
    ve.add_argument("artifact", nargs="?", metavar="STAGE/KEY")

    rs = sub.add_parser("render-scene", help="render a scene: CAM_FRONT frames beside a bird's-eye view")
    rs.add_argument("scene", help="scene name, e.g. scene-0003")
    rs.add_argument("--out", default=None, help="output .png (sheet) or .gif (animation)")
    rs.add_argument("--dataroot", help="nuScenes dataroot (default: the dataset artifact of the latest run)")
    rs.add_argument("--version", help="nuScenes version (with --dataroot)")
    rs.add_argument("--every", type=int, default=1, help="use every n-th keyframe")
    return ap


def _store(args):
    from kept_lib.store import ArtifactStore

    return ArtifactStore(args.store) if args.store else ArtifactStore()


def _load(args):
    """Definition, validated config and plan — before any Prefect start-up, so bad input fails fast."""
    from kept_lib.pipeline import load_definition

    definition = load_definition(args.pipeline)
    files = definition.config_files(args.config)
    overrides = list(args.overrides)
    if args.store:
        overrides.append(f"store.root={args.store}")
    cfg = definition.load_config(files, overrides)
    return definition, files, overrides, cfg


def _export_store_root(cfg) -> None:
    """A ``store.root`` the config names becomes ``KEPT_ARTIFACTS`` for the flows this process starts."""
    from kept_lib.store import configured_root

    if store_root := configured_root(cfg):
        os.environ["KEPT_ARTIFACTS"] = str(Path(store_root).expanduser().resolve())


def _preflight(cfg, the_plan) -> None:
    """Checks of inputs outside the store, so a wrong path fails before an hour of upstream stages."""
    vlm = getattr(cfg, "vlm", None)
    if vlm is not None and "backbone" in the_plan and vlm.model != "tiny":
        from kept_lib.vlm.backbone import read_model_type

        read_model_type(Path(vlm.model).expanduser())  # StageInputError naming the path -> exit 2
    dataset = getattr(cfg, "dataset", None)
    if dataset is not None and getattr(dataset, "source", None) == "nuscenes" and "dataset" in the_plan:
        from kept_lib.stage_api import StageInputError

        root = Path(dataset.dataroot).expanduser()
        if not (root / dataset.version).is_dir():
            raise StageInputError(f"dataset.dataroot {root} has no {dataset.version}/ table folder")


def cmd_run(args) -> int:
    from kept_lib.pipeline import plan

    definition, files, overrides, cfg = _load(args)
    target = args.stage or args.until
    if target and target not in definition.graph.names:
        raise SystemExit(f"kept: unknown stage {target!r}; stages: {', '.join(definition.graph.names)}")
    the_plan = plan(definition.graph, cfg, until=target)  # validates the DAG for this config
    _preflight(cfg, the_plan)
    for f in args.force:
        if f not in definition.graph.names:
            raise SystemExit(f"kept: --force names unknown stage {f!r}; stages: {', '.join(definition.graph.names)}")
    _export_store_root(cfg)
    started = time.perf_counter()
    say(f"kept: {len(the_plan.stages)} stages planned ({', '.join(the_plan.names)})")
    result = None
    if not args.prefect and not (target and target not in the_plan):  # a disabled target: the flow says so
        from flows.cached_run import run_if_all_cached

        command = (f"stage {args.stage}" if args.stage else
                   "kept-pipeline" if args.pipeline == KEPT_DEFINITION else "kept-graph")
        result = run_if_all_cached(the_plan, cfg, command, force=args.force)
    if result is None:
        result = _run_flow(args, cfg, files, overrides)
    _print_outcome(result, time.perf_counter() - started)
    return 0


def _run_flow(args, cfg, files: list[str], overrides: list[str]) -> dict:
    """Run the pipeline (or one stage) as a Prefect flow; the flows' result dict."""
    from flows.runner import with_task_runner

    set_console_level(args.verbose)
    if args.stage and args.pipeline == KEPT_DEFINITION:
        from flows.stages import STAGE_FLOWS

        return with_task_runner(STAGE_FLOWS[args.stage], cfg)(files, overrides, force=args.stage in args.force, upstream=args.upstream)
    if args.stage:
        from flows.stages import run_single_stage
        from prefect import flow

        single = with_task_runner(flow(run_single_stage, name=f"kept-{args.stage.replace('_', '-')}", log_prints=True,
                                       persist_result=False), cfg)
        return single(args.pipeline, args.stage, files, overrides, force=args.stage in args.force, upstream=args.upstream)
    if args.pipeline == KEPT_DEFINITION:
        from flows.pipeline import kept_pipeline

        return with_task_runner(kept_pipeline, cfg)(files, overrides, args.force, args.until)
    from flows.graph_flow import graph_pipeline

    return with_task_runner(graph_pipeline, cfg)(args.pipeline, files, overrides, args.force, args.until)


def _print_outcome(result: dict, elapsed: float) -> None:
    """After the stage lines: the run, the last stage's headline numbers, and (last, on stdout) its result."""
    from flows.console import headline, result_path, status_counts
    from kept_lib.store import ArtifactStore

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
    for variant in ablation_variants(args.ablation, cfg):  # every variant validates, and its inputs exist, up front
        variant_cfg = definition.load_config(files, [*overrides, *variant.overrides])
        # the stages it runs (each variant's flow plans its keys; hashing the code here would cost ~1 s each)
        _preflight(variant_cfg, [s.name for s in definition.graph.stages if s.enabled(variant_cfg)])
    _export_store_root(cfg)
    from flows.ablations import ablation_flow

    set_console_level(args.verbose)
    say(f"kept: ablation {args.ablation}, one line per variant")
    result = ablation_flow(args.ablation, args.config, overrides)
    table = Path(result["artifact"]) / "table.md"
    print(table.read_text(), end="", flush=True)
    print(table, flush=True)  # last line: where the table is (the ablation artifact)
    return 0


def cmd_plan(args) -> int:
    from kept_lib.pipeline import plan
    from kept_lib.store import ArtifactStore

    definition, _, _, cfg = _load(args)
    store = ArtifactStore.for_config(cfg)
    the_plan = plan(definition.graph, cfg)
    width = max(len(s.name) for s in the_plan.stages)
    for s in the_plan.stages:
        damage = store.check(s.name, s.key)
        state = "stored" if damage is None else ("to compute" if damage.reason == "missing" else f"damaged: {damage.reason}")
        parents = ", ".join(s.parents) or "-"
        print(f"{s.name:<{width}}  {s.key[:12]}  code {s.code_version[:8]}  {state:<10}  <- {parents}")
    skipped = [n for n in definition.graph.names if n not in the_plan]
    if skipped:
        print(f"(switched off: {', '.join(skipped)})")
    return 0


def cmd_config(args) -> int:
    from kept_lib.configuration import dump_yaml

    _, _, _, cfg = _load(args)
    print(dump_yaml(cfg), end="")
    return 0


def cmd_lineage(args) -> int:
    from kept_lib.lineage import lineage_tree, resolve_target

    store = _store(args)
    stage, key = resolve_target(store, args.target)
    print(lineage_tree(store, stage, key))
    return 0


def cmd_artifacts(args) -> int:
    from kept_lib.lineage import latest_run, run_statuses

    store = _store(args)
    statuses = run_statuses(latest_run(store))
    rows = [m for m in store.iter_manifests() if not args.stage or m["stage"] == args.stage]
    if not rows:
        print(f"(no artifacts in {store.root})")
        return 0
    for m in sorted(rows, key=lambda m: (m["stage"], m.get("created", ""))):
        size = sum(f["size"] for f in m.get("files", {}).values()) / 1e6
        st = statuses.get((m["stage"], m["key"]), "-")
        print(f"{m['stage']:<10} {m['key'][:12]}  {m.get('created', '')[:19]}  {size:9.2f} MB  {m.get('seconds', 0):8.1f} s  {st}")
    return 0


def cmd_show(args) -> int:
    from kept_lib.lineage import describe_artifact, resolve_target

    store = _store(args)
    stage, key = resolve_target(store, args.artifact)
    print(describe_artifact(store, stage, key))
    return 0


def cmd_verify(args) -> int:
    store = _store(args)
    targets = [store.resolve(args.artifact).manifest] if args.artifact else list(store.iter_manifests())
    bad = 0
    for m in targets:
        damage = store.check(m["stage"], m["key"], deep=True)
        print(f"{m['stage']}/{m['key'][:12]}  {'ok' if damage is None else 'DAMAGED: ' + damage.reason}")
        bad += damage is not None
    return 1 if bad else 0


def cmd_render_scene(args) -> int:
    from kept_lib.synthetic.view import render_scene_preview

    if args.dataroot:
        dataroot, version = Path(args.dataroot), args.version or "v1.0-mini"
    else:
        from kept_lib.dataset import get_dataroot
        from kept_lib.lineage import resolve_target

        store = _store(args)
        stage, key = resolve_target(store, "dataset")
        dataroot, version = get_dataroot(store.view(stage, key))
    out = Path(args.out or f"{args.scene}.png")
    render_scene_preview(dataroot, version, args.scene, out, every=args.every)
    print(out)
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
    "render-scene": cmd_render_scene,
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
              "kept_lib.finetune.launch --stage NAME ...` (docs/finetune.md, Multi-GPU)", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    set_console_level(args.verbose)  # quiet unless -v: flows/console.py prints the run's own lines
    for noisy in ("httpx", "httpcore", "urllib3"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    if args.store:
        os.environ["KEPT_ARTIFACTS"] = str(Path(args.store).expanduser().resolve())
    configure_prefect_env(verbose=args.verbose)
    from kept_lib.configuration import ConfigError
    from kept_lib.stage_api import StageInputError
    from kept_lib.store import StoreError

    program = argv is None and args.command in ("run", "ablate")  # a program, not an in-process call
    if program:
        from flows.shutdown import exit_on_sigterm

        exit_on_sigterm()
    rc = 1
    try:
        rc = COMMANDS[args.command](args)
        return rc
    except (ConfigError, StoreError, StageInputError) as e:
        print(f"kept: {e}", file=sys.stderr)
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


def _interrupting_signal(e: BaseException) -> int | None:
    """The signal behind ``e``: Ctrl-C, a SIGTERM (flows/shutdown.py), or Prefect's TerminationSignal."""
    from flows.shutdown import Terminated

    if isinstance(e, KeyboardInterrupt):
        return signal.SIGINT
    if isinstance(e, Terminated):
        return e.signum
    if type(e).__name__ == "TerminationSignal":  # prefect.exceptions, not imported on the cached path
        return int(getattr(e, "signal", signal.SIGTERM))
    return None


if __name__ == "__main__":
    sys.exit(main())

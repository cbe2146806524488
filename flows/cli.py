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
    kept results --compare A.json B.json ...          KEPT of several results files side by side (both protocols)
    kept render-scene SCENE [--out FILE]              front-camera frames beside a bird's-eye view
    kept export-predictions [EVALUATE] --out FILE [--frame ego|lidar] [--method NAME]
                                                      one method's predictions as {sample_token: [[x, y] x 6]} JSON
    kept score FILE [--against EVALUATE] [--frame ego|lidar] [--label NAME]
                                                      score such a file with evaluate's protocols and sample set

``--store DIR`` goes before or after the subcommand.
"""

from __future__ import annotations

import argparse
import gc
import logging
import os
import re
import signal
import sys
from pathlib import Path

from flows.commands.common import UsageError
from flows.commands.inspect import cmd_artifacts, cmd_diff, cmd_lineage, cmd_render_scene, cmd_runs, cmd_show
from flows.commands.results import cmd_export_predictions, cmd_results, cmd_score
from flows.commands.run import cmd_ablate, cmd_plan, cmd_run, cmd_server
from flows.commands.store import cmd_config, cmd_gc, cmd_verify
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
    re_.add_argument("--compare", nargs="+", type=Path, metavar="FILE",
                     help="do not read the store: render one block comparing KEPT in these results files (per-step "
                          "L2 and collision under both protocols, a row per file; needs --block with --readme)")
    re_.add_argument("--readme", type=Path, metavar="FILE",
                     help="rewrite the <!-- results:begin/end --> block of this Markdown file from the results")
    re_.add_argument("--block", metavar="NAME", default=None,
                     help="with --readme: the block <!-- results:NAME:begin/end --> instead (a second table, e.g. a preset's)")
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
    program = argv is None and args.command in ("run", "ablate")  # a program, not an in-process call
    if program and (rc := _run_in_warm_process()) is not None:
        return rc
    from kept_lib.engine.config_loading import ConfigError
    from kept_lib.engine.stage_api import StageInputError
    from kept_lib.engine.dag import DagError
    from kept_lib.engine.key_locks import interrupt_lock_waits_on_signals
    from kept_lib.engine.store import StoreError
    from flows.temporary_server import ServerStartError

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
    except ServerStartError as e:  # not the user's input (exit 1), but no traceback: what failed, in one line
        print(f"kept: {bounded_message(e)}", file=sys.stderr)
        rc = 1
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
            # The interpreter's last collections at exit walk every object the imports made (Prefect's
            # pydantic schemas above all): 0.4-0.7 s of a one-stage recompute on 2 cores. Frozen objects are
            # left to the process's end; every exit handler (Prefect's drains, the temporary server's stop)
            # still runs.
            gc.freeze()


def _run_in_warm_process() -> int | None:
    """The command's exit status from `kept server`'s warm process (flows/warm_process.py: Prefect imported
    once, not by every run), or None where this run does not go to it: no `kept server` is the run's Prefect
    API, the warm process is not up yet or has other settings, or this is the warm process's own child."""
    from flows.server import running_server_url, server_home
    from flows.warm_client import CHILD_ENV, run_in_warm_process

    if os.environ.get(CHILD_ENV) or (url := running_server_url()) is None or os.environ.get("PREFECT_API_URL") != url:
        return None
    return run_in_warm_process(server_home())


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

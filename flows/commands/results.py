"""``kept results``, ``export-predictions`` and ``score``: the figures the docs quote, one method's
predictions as a file, and another planner's file scored like evaluate."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from flows.commands.common import UsageError, load_definition_and_config, resolve_planned
from kept_lib.engine.execute import say


def cmd_results(args) -> int:
    """``kept results``: the results file from the planned evaluate artifact (+ spread runs), and the README block."""
    import shlex

    from kept_lib.engine.lineage import config_digest
    from kept_lib.results import build_results, read_results, render_block, replace_block, seed_overrides, write_results
    from kept_lib.engine.store import StoreError

    if args.compare:
        return _compare_results(args)
    if args.from_file:
        results = read_results(args.from_file)
    else:
        if not args.out:
            raise StoreError("results: give --out FILE (e.g. docs/results.json), or --from FILE --readme README.md")
        main_target = resolve_planned(args, "evaluate")
        _, files, _, cfg = load_definition_and_config(args)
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
            spread.append((resolve_planned(variant, "evaluate").key, how))
        results = build_results(main_target.store, main_target.key, config_digest=config_digest(cfg.model_dump(mode="json")),
                                config_files=list(args.config), overrides=list(args.overrides), spread=spread,
                                command=" ".join(["kept results", *sys.argv[2:]]) if sys.argv[1:2] == ["results"] else "kept results")
        print(write_results(args.out, results))
        report = main_target.store.path_for("evaluate", main_target.key) / "report.html"
        print(f"report of the quoted run: {report} ({_screenshot_hint(args.out, report)})")
    source = str(args.from_file or args.out)  # the block names the file it comes from, as the user named it
    if args.readme:
        block = render_block(results, source=source, name=args.block)
        text = replace_block(args.readme.read_text(encoding="utf-8"), block, str(args.readme), name=args.block)
        args.readme.write_text(text, encoding="utf-8")
        print(f"{args.readme}: results block{f' {args.block!r}' if args.block else ''} rewritten from {source}")
    elif args.from_file:
        print(render_block(results, source=source, name=args.block))
    return 0


def _compare_results(args) -> int:
    """``kept results --compare A.json B.json ...``: one block with KEPT of each results file, printed or written
    into ``--readme`` as block ``--block`` (a comparison is never the README's main block)."""
    from kept_lib.results import read_results, render_comparison, replace_block

    if args.out or args.from_file:
        raise UsageError("results: --compare renders from results files; it takes neither --out nor --from")
    if args.readme and not args.block:
        raise UsageError("results: --compare with --readme needs --block NAME (the main block is one run's)")
    runs = [(str(path), read_results(path)) for path in args.compare]
    block = render_comparison(runs, name=args.block or "comparison")
    if not args.readme:
        print(block)
        return 0
    text = replace_block(args.readme.read_text(encoding="utf-8"), block, str(args.readme), name=args.block)
    args.readme.write_text(text, encoding="utf-8")
    print(f"{args.readme}: results block {args.block!r} rewritten from {len(runs)} results files")
    return 0


def _screenshot_hint(results_file: Path, report: Path) -> str:
    """The screenshot command for a results file: the docs' own picture only when the file is the docs'
    (docs/results.json of this checkout); any other results file gets a report.png beside it."""
    script = Path(__file__).resolve().parents[2] / "bench" / "screenshot_report.py"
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


def _evaluate_artifact(args, target: str):
    """The evaluate artifact ``target`` names: ``evaluate`` is the one the config (+ overrides) plans, as for
    show and lineage; ``STAGE/KEY`` or a key prefix names one directly."""
    from kept_lib.evaluation.export import evaluate_parents

    if "=" in target:  # `kept export-predictions predict.top_k=2 --out f.json`: an override, not an artifact
        args.overrides, target = [target, *args.overrides], "evaluate"
    t = resolve_planned(args, target)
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

"""The results file: the one place the docs' demo figures come from.

``kept results --out docs/results.json`` reads the evaluate artifact a config plans (and, for the run-to-run
spread, other evaluate artifacts: other seeds, other machines) and writes one JSON file naming the run (key,
date, config digest, overrides), the machine it ran on, what it is (dataset, backbone) and every metric.
``kept results --from docs/results.json --readme README.md`` renders the Markdown block between
``<!-- results:begin -->`` and ``<!-- results:end -->`` from that file; a test checks the README block and
the file agree, so no hand-typed figure can drift from a real run.
"""

from __future__ import annotations

import json
import math
import re
import statistics
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from kept_lib.input_protocol import INPUT_PROTOCOLS, MARKS_LEGEND
from kept_lib.evaluation.provenance import evaluation_provenance
from kept_lib.engine.lineage import iter_runs
from kept_lib.engine.store import ArtifactStore, StoreError
from kept_lib.engine.store_files import write_json_atomic

RESULTS_SCHEMA = 1
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
BLOCK_NAME = re.compile(r"[a-z0-9][a-z0-9_-]{0,39}")


def block_markers(name: str | None = None) -> tuple[str, str]:
    """The begin and end markers of the results block ``name`` (None: the README's main block,
    ``BEGIN`` / ``END``; a name: ``<!-- results:NAME:begin -->``, for a second table such as a preset's)."""
    if name is None:
        return BEGIN, END
    if not BLOCK_NAME.fullmatch(name):
        raise StoreError(f"results block name {name[:60]!r}: use 1-40 of a-z, 0-9, _ and -")
    return f"<!-- results:{name}:begin -->", f"<!-- results:{name}:end -->"
BLOCK_COLUMNS = ("L2_1s", "L2_2s", "L2_3s", "L2_avg", "Col_avg")  # what the block quotes, per method
SPREAD_COLUMN = "L2_avg"
MACHINE_FIELDS = ("platform", "machine", "cpu_count", "python", "torch")
# What `kept results --seeds` varies for the run-to-run spread: every seed of a model's initialisation or training
# order (encoder, k-means, tiny backbone, LoRA stages, baseline MLP). The world and the split stay, so every run
# is scored on the same test clips.
TRAINING_SEEDS = ("encoder.seed", "kb.seed", "vlm.seed", "pretrain.seed", "stage_a.seed", "stage_b.seed",
                  "stage_c.seed", "baselines.mlp.seed")


def seed_overrides(seed: int) -> list[str]:
    """The overrides of one ``--seeds`` run: every training seed set to ``seed``."""
    return [f"{name}={int(seed)}" for name in TRAINING_SEEDS]


def _evaluate_manifest(store: ArtifactStore, key: str) -> dict[str, Any]:
    m = store.read_manifest("evaluate", key)
    if m is None or store.check("evaluate", key) is not None:
        raise StoreError(f"evaluate/{key[:12]} is not (whole) in the store {store.root}")
    if not isinstance((m.get("summary") or {}).get("metrics"), dict):
        raise StoreError(f"evaluate/{key[:12]}: its manifest summary has no metrics")
    return m


def _run_of(store: ArtifactStore, key: str) -> dict[str, Any]:
    """The run that computed the evaluate artifact, and the newest run that used it (from ``_runs/``)."""
    touched = [(r, s) for r in iter_runs(store) for s in r.get("stages", []) if s.get("stage") == "evaluate"
               and s.get("key") == key]
    computed = [(r, s) for r, s in touched if s.get("status") in ("computed", "forced", "repaired")]
    out: dict[str, Any] = {"computed_by_run": None, "latest_run": None}
    if computed:
        r, s = computed[-1]
        out["computed_by_run"] = {"run_id": r.get("run_id"), "started": r.get("started"), "command": r.get("command"),
                                  "config_digest": r.get("config_digest"), "evaluate_seconds": s.get("seconds")}
    if touched:
        out["latest_run"] = touched[-1][0].get("run_id")
    return out


def spread_of(metric_sets: list[dict[str, dict[str, dict[str, Any]]]]) -> dict[str, Any]:
    """Run-to-run spread of every metric over several evaluate summaries' ``metrics``.

    Args:
        metric_sets: one ``metrics[protocol][method][column]`` per run (the first is the quoted run).

    Returns:
        ``{protocol: {method: {column: {"n", "mean", "std", "min", "max"}}}}`` over the runs holding the value;
        ``std`` is the sample standard deviation (None for one run).
    """
    first = metric_sets[0]
    out: dict[str, Any] = {}
    for proto, methods in first.items():
        for method, cols in methods.items():
            for col in cols:
                if col == "n_samples":
                    continue
                vals = [float(m[proto][method][col]) for m in metric_sets
                        if m.get(proto, {}).get(method, {}).get(col) is not None]
                vals = [v for v in vals if math.isfinite(v)]
                if not vals:
                    continue
                out.setdefault(proto, {}).setdefault(method, {})[col] = {
                    "n": len(vals), "mean": statistics.fmean(vals), "std": statistics.stdev(vals) if len(vals) > 1 else None,
                    "min": min(vals), "max": max(vals)}
    return out


def build_results(store: ArtifactStore, key: str, *, config_digest: str, config_files: list[str],
                  overrides: list[str], spread: list[tuple[str, str]] = (), command: str = "") -> dict[str, Any]:
    """The results record of evaluate artifact ``key`` (see the module docstring).

    Args:
        store: the store holding the artifacts.
        key: the quoted evaluate artifact (the one the config plans).
        config_digest: the whole-config digest that planned it (``lineage.config_digest``).
        config_files / overrides: what that config was made of.
        spread: ``(key, how it was named)`` of further evaluate artifacts for the run-to-run spread.
        command: the command line, recorded.

    Raises:
        StoreError: an artifact is missing, damaged or has no metrics.
    """
    m = _evaluate_manifest(store, key)
    parents = {p: store.read_manifest(p.split("#")[0], k) for p, k in (m.get("parents") or {}).items()}
    prov = evaluation_provenance(key, m.get("config", {}), parents)
    env = m.get("environment") or {}
    summary = m["summary"]
    others = [(k, how, _evaluate_manifest(store, k)) for k, how in spread if k != key]
    runs = [{"key": key, "how": "the quoted run", "created": m.get("created")}] + [
        {"key": k, "how": how, "created": om.get("created")} for k, how, om in others]
    return {
        "schema": RESULTS_SCHEMA,
        "generated": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": command,
        "run": {"evaluate": f"evaluate/{key}", "key": key, "created": m.get("created"), "config_digest": config_digest,
                "config_files": list(config_files), "overrides": list(overrides), **_run_of(store, key)},
        # the machine that computed the artifact (its manifest's environment); None where not recorded
        "machine": {f: env.get(f) for f in MACHINE_FIELDS},
        # the numeric environment it computed under (mode, CPU, kernel level, threads, MKL / oneDNN, GPU): `kept
        # show` compares every artifact's with it and says when they differ (docs/reproducibility.md)
        "numerics": env.get("numerics"),
        "provenance": {"dataset": prov["dataset"]["text"], "backbone": prov["backbone"]["text"],
                       "decoding": prov["decoding"]["text"], "demo_backbone": prov["demo_backbone"],
                       "evaluate_config_digest": prov["config_digest"]},
        "sample_set": {k: summary.get(k) for k in ("subset", "n_evaluated", "n_failed", "failure_policy", "parse_rate",
                                                    "n_fallback_used", "failures_by_reason")},
        # each row's input protocol (kept_lib/input_protocol.py): the block marks `*` ego status, `†` GT command
        "input_protocols": summary.get("input_protocols") or {},
        "metrics": summary["metrics"],
        "spread": {"n_runs": len(runs), "runs": runs,
                   "metrics": spread_of([summary["metrics"]] + [om["summary"]["metrics"] for _, _, om in others]),
                   "note": ("min / max / sample std over the listed runs' evaluate artifacts" if others else
                            "one run only: no run-to-run spread measured (add --spread-key / --spread-run)")},
    }


def write_results(path: Path, results: dict[str, Any]) -> Path:
    write_json_atomic(Path(path), results)
    return Path(path)


def read_results(path: Path) -> dict[str, Any]:
    path = Path(path)
    try:
        results = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise StoreError(f"results file {path} does not exist (write it with `kept results --out {path}`)") from None
    except json.JSONDecodeError as e:
        raise StoreError(f"results file {path} is not valid JSON ({e})") from None
    if not isinstance(results, dict) or results.get("schema") != RESULTS_SCHEMA or "metrics" not in results:
        raise StoreError(f"results file {path} is not a kept results file (schema {RESULTS_SCHEMA})")
    return results


def _num(v: Any) -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{float(v):.2f}"


def render_block(results: dict[str, Any], protocols: tuple[str, ...] = ("uniad_noavg",),
                 source: str = "docs/results.json", name: str | None = None) -> str:
    """The Markdown between the markers of block ``name`` (markers included): provenance line, one table per
    protocol. ``source`` is the results file the block says it was generated from (as the user named it)."""
    begin, end = block_markers(name)
    run, mach, prov, spread = results["run"], results["machine"], results["provenance"], results["spread"]
    overrides = " ".join(run["overrides"]) or "none"
    files = ", ".join(run["config_files"]) or "default config"
    machine = (f"{mach.get('platform')}, {mach.get('cpu_count')} CPUs" if mach.get("platform")
               else "machine not recorded in the artifact")
    lines = [begin,
             f"Generated by `kept results` from `{source}`: `{run['evaluate'][:21]}` created "
             f"{str(run['created'])[:19]} UTC on {machine}; config digest `{run['config_digest']}` ({files}; overrides "
             f"{overrides}). Dataset: {prov['dataset']}. Backbone: {prov['backbone']}. Scored "
             f"{results['sample_set'].get('n_evaluated')} clips of `{results['sample_set'].get('subset')}`, "
             f"{results['sample_set'].get('n_failed')} KEPT failures scored as "
             f"`{results['sample_set'].get('failure_policy')}`{_parse_text(results['sample_set'])}.", ""]
    if isinstance(results.get("numerics"), dict):  # results files from before issue 33 have none
        from kept_lib.engine.numerics import describe_numerics

        lines += [f"Numerics: {describe_numerics(results['numerics'])} (docs/reproducibility.md).", ""]
    if prov.get("demo_backbone"):
        lines += ["**Demo backbone: these numbers test the pipeline, they are not the paper's.**", ""]
    n_runs = spread["n_runs"]
    for proto in protocols:
        methods = results["metrics"].get(proto)
        if not methods:
            continue
        lines += [f"{proto} (L2 in m, collision in %; spread: L2 Avg min–max over {n_runs} run(s))", "",
                  "| method | L2 1s | L2 2s | L2 3s | L2 Avg | Col Avg | L2 Avg spread |",
                  "|---|---|---|---|---|---|---|"]
        for method, cols in sorted(methods.items()):  # the same order from memory and from the sorted JSON file
            sp = spread["metrics"].get(proto, {}).get(method, {}).get(SPREAD_COLUMN)
            sp_text = f"{_num(sp['min'])}–{_num(sp['max'])}" if sp and sp["n"] > 1 else "–"
            lines.append(f"| {_marked(method, results)} | " + " | ".join(_num(cols.get(c)) for c in BLOCK_COLUMNS) + f" | {sp_text} |")
        lines.append("")
    if results.get("input_protocols"):
        kept = results["input_protocols"].get("KEPT")
        lines += [f"KEPT input protocol: `{kept or '?'}`. {MARKS_LEGEND}; `?` = not stated.", ""]
    if prov.get("decoding"):
        lines += [f"KEPT decoding: {prov['decoding']}.", ""]
    lines += [f"Run-to-run spread: {spread['note']}.", end]
    return "\n".join(lines)


COMPARISON_PROTOCOLS = ("uniad_noavg", "stp3_temavg")
COMPARISON_COLUMNS = ("L2_1s", "L2_2s", "L2_3s", "L2_avg", "Col_1s", "Col_2s", "Col_3s", "Col_avg")
COMPARED_METHOD = "KEPT"
#: What every compared run must share to be compared row by row: the same world, the same clips, the same scoring
#: of failures. A results file records no clip list, so the sample set's subset and size stand for its clips (one
#: clips artifact makes both); two worlds whose dataset text, subset and clip count all agree would pass.
_COMPARABLE = (("dataset", lambda r: r["provenance"]["dataset"]), ("subset", lambda r: r["sample_set"].get("subset")),
               ("clips scored", lambda r: r["sample_set"].get("n_evaluated")),
               ("failure policy", lambda r: r["sample_set"].get("failure_policy")))


#: The fields a compared results file must hold, (section, field, type): a file that lacks one is refused by name.
_COMPARED_FIELDS = (("run", "evaluate", str), ("run", "config_files", list), ("run", "overrides", list),
                    ("sample_set", "subset", str), ("sample_set", "n_evaluated", int),
                    ("provenance", "dataset", str), ("provenance", "backbone", str))


def _check_comparable_fields(source: str, results: dict[str, Any]) -> None:
    for section, field_name, kind in _COMPARED_FIELDS:
        value = results.get(section, {}).get(field_name) if isinstance(results.get(section), dict) else None
        if not isinstance(value, kind):
            raise StoreError(f"results --compare: {source} has no {section}.{field_name} ({kind.__name__}); "
                             f"rewrite it with `kept results --out`")
    if not isinstance(results["metrics"].get(COMPARISON_PROTOCOLS[0], {}).get(COMPARED_METHOD), dict):
        raise StoreError(f"results --compare: {source} has no {COMPARED_METHOD} row under {COMPARISON_PROTOCOLS[0]}")


def render_comparison(runs: list[tuple[str, dict[str, Any]]], name: str) -> str:
    """The Markdown of block ``name`` comparing KEPT across several results files (one row per file, in the
    given order): the per-step L2 and collision under UniAD NoAvg and ST-P3 TemAvg, and for each run its
    evaluate key, config and overrides, numeric mode, failures and parse rate.

    Args:
        runs: ``(source, results)`` pairs: the results file as the user named it, and its content.
        name: the block's name (a comparison is always a named block).

    Raises:
        StoreError: fewer than two runs, a run without KEPT's metrics or a field the block shows
            (``_COMPARED_FIELDS``), or runs that do not share a world, a sample set and a failure policy (then
            their rows are not comparable).
    """
    if len(runs) < 2:
        raise StoreError("results --compare: give at least two results files")
    begin, end = block_markers(name)
    for source, results in runs:
        _check_comparable_fields(source, results)
    first_source, first = runs[0]
    for what, value in _COMPARABLE:
        for source, results in runs[1:]:
            if value(results) != value(first):
                raise StoreError(f"results --compare: {source} and {first_source} differ in {what} "
                                 f"({str(value(results))[:80]!r} vs {str(value(first))[:80]!r}): not comparable")
    sources = ", ".join(f"`{source}`" for source, _ in runs)
    sample = first["sample_set"]
    lines = [begin,
             f"Generated by `kept results --compare` from {sources}: {COMPARED_METHOD} of each run, scored on the same "
             f"{sample.get('n_evaluated')} clips of `{sample.get('subset')}` of one world ({first['provenance']['dataset']}); "
             f"a failure is scored as `{sample.get('failure_policy')}`.", "",
             "| run | evaluate | config (overrides) | numerics | backbone | KEPT input protocol | failed | parse rate |",
             "|---|---|---|---|---|---|---|---|"]
    for i, (source, results) in enumerate(runs, start=1):
        run, sample = results["run"], results["sample_set"]
        config = f"{', '.join(run['config_files']) or 'default config'} ({' '.join(run['overrides']) or 'none'})"
        mode = (results.get("numerics") or {}).get("mode", "?")
        parse = "–" if sample.get("parse_rate") is None else f"{sample['parse_rate']:.3f}"
        backbone = re.split(r":| \(", results["provenance"]["backbone"], maxsplit=1)[0]  # its name, not its story
        protocol = (results.get("input_protocols") or {}).get(COMPARED_METHOD)
        marks = _marks(COMPARED_METHOD, results) if protocol else ""
        lines.append(f"| {i} | `{run['evaluate'][:21]}` | {config} | {mode} | {backbone} | "
                     f"`{protocol or '?'}` {marks or ''}".rstrip() + f" | {sample.get('n_failed')} | {parse} |")
    lines += ["", f"{MARKS_LEGEND}; `?` = not stated.", ""]
    for proto in COMPARISON_PROTOCOLS:
        lines += [f"{COMPARED_METHOD}, {proto} (L2 in m, collision in %)", "",
                  "| run | " + " | ".join(c.replace("_", " ").replace("avg", "Avg") for c in COMPARISON_COLUMNS) + " |",
                  "|---|" + "---|" * len(COMPARISON_COLUMNS)]
        for i, (_, results) in enumerate(runs, start=1):
            cols = results["metrics"].get(proto, {}).get(COMPARED_METHOD, {})
            lines.append(f"| {i} | " + " | ".join(_num(cols.get(c)) for c in COMPARISON_COLUMNS) + " |")
        lines.append("")
    lines.append(end)
    return "\n".join(lines)


def _marks(method: str, results: dict[str, Any]) -> str:
    """The paper's marks of ``method``'s input protocol (``*`` ego status, ``†`` GT command; ``?`` unknown)."""
    protocols = results.get("input_protocols")
    if not protocols:  # a results file from before the protocols were recorded
        return ""
    p = INPUT_PROTOCOLS.get(protocols.get(method))
    return p.marks if p else "?"


def _marked(method: str, results: dict[str, Any]) -> str:
    """``method`` with its marks (``_marks``)."""
    return f"{method}{_marks(method, results)}"


def _parse_text(sample_set: dict[str, Any]) -> str:
    """", parse rate 0.97 (failures by reason: ...)" when the evaluate summary recorded it."""
    if sample_set.get("parse_rate") is None:
        return ""
    reasons = ", ".join(f"{k} {v}" for k, v in sorted((sample_set.get("failures_by_reason") or {}).items()))
    return (f" (parse rate {sample_set['parse_rate']:.3f}; fallbacks filled by predict "
            f"{sample_set.get('n_fallback_used')}, not scored as the model's answer"
            + (f"; failures by reason: {reasons}" if reasons else "") + ")")


def replace_block(text: str, block: str, where: str = "the file", name: str | None = None) -> str:
    """``text`` with its results block ``name`` replaced by ``block`` (exactly one begin and one end marker)."""
    begin, end = block_markers(name)
    if text.count(begin) != 1 or text.count(end) != 1 or text.index(begin) > text.index(end):
        raise StoreError(f"{where} needs exactly one {begin} ... {end} block")
    return re.sub(re.escape(begin) + r".*?" + re.escape(end), lambda _: block, text, count=1, flags=re.S)


def read_block(text: str, name: str | None = None) -> str | None:
    """The results block ``name`` of ``text`` (markers included), or None."""
    begin, end = block_markers(name)
    m = re.search(re.escape(begin) + r".*?" + re.escape(end), text, flags=re.S)
    return m.group(0) if m else None

"""The evaluate tables: the Table-2-style metric table (columns, input marks, failure block, Markdown) and
the paper-style ablation table built from several evaluate runs."""

from __future__ import annotations

import json
from collections.abc import Iterable
from typing import Any

import numpy as np
import pandas as pd

from kept_lib.input_protocol import INPUT_PROTOCOLS, MARKS_LEGEND

METRIC_COLUMNS = [f"L2_{k}" for k in ("1s", "2s", "3s", "avg")] + [f"Col_{k}" for k in ("1s", "2s", "3s", "avg")]
EXACT_COLUMNS = [f"ColOBB_{k}" for k in ("1s", "2s", "3s", "avg")]  # kept_obb: KEPT's own oriented-box metric


# ------------------------------------------------------------------------------------------ the metric table


def label_inputs(table: pd.DataFrame, inputs: dict[str, str | None]) -> pd.DataFrame:
    """Add, after ``method``, each row's input protocol and its two flags (None where unknown).

    Args:
        table: rows with a ``method`` column.
        inputs: method -> input protocol name (``kept_lib.input_protocol``), or None.

    Returns:
        ``table`` with ``input_protocol``, ``ego_status`` (``*``, paper Table 2) and ``gt_command``
        (``†``: reads the GT-derived navigation command) columns.
    """
    at = list(table.columns).index("method") + 1
    proto = table["method"].map(lambda m: inputs.get(m))
    flag = lambda attr: proto.map(lambda p: getattr(INPUT_PROTOCOLS[p], attr) if p in INPUT_PROTOCOLS else None)  # noqa: E731
    for i, (name, col) in enumerate((("input_protocol", proto), ("ego_status", flag("ego_status")),
                                     ("gt_command", flag("command")))):
        table.insert(at + i, name, col)
    return table


def add_failure_columns(table: pd.DataFrame, label: str, counts: dict[str, Any], policy: str) -> None:
    """The failure block (``failures.failure_counts``) as columns of ``label``'s rows; other rows: 0 failed."""
    mine = (table["method"] == label).to_numpy()
    fb = counts["n_fallback_used"]
    table["n_failed"] = np.where(mine, counts["n_failed"], 0)
    table["n_parsed"] = np.where(mine, counts["n_parsed"], table["n_samples"])
    table["parse_rate"] = np.where(mine, np.nan if counts["parse_rate"] is None else counts["parse_rate"], np.nan)
    table["n_fallback_used"] = np.where(mine, np.nan if fb is None else fb, np.nan)
    table["failures_by_reason"] = np.where(mine, json.dumps(counts["failures_by_reason"], sort_keys=True), "{}")
    table["failure_policy"] = policy


def metric_table(rows: list[dict], inputs: dict[str, str | None], kept_label: str, counts: dict[str, Any],
                 policy: str) -> pd.DataFrame:
    """``table.parquet``: the scored rows (``scoring.score_methods``) with input marks and the failure block.

    Args:
        rows: one dict per (protocol, method).
        inputs: method -> input protocol name, or None.
        kept_label: the KEPT row's method name (the failure block goes on its rows).
        counts: ``failures.failure_counts`` of KEPT's predictions. policy: how failures were scored.
    """
    table = label_inputs(pd.DataFrame(rows), inputs)
    add_failure_columns(table, kept_label, counts, policy)
    return table


# ------------------------------------------------------------------------------------------------ Markdown


def _fmt(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def input_protocol_line(kept_label: str, protocol: str | None) -> str:
    """One sentence naming the input protocol of the KEPT row (for table.md and the report)."""
    p = INPUT_PROTOCOLS.get(protocol)
    if p is None:
        return f"{kept_label} input protocol: unknown (the predict artifact names none)."
    return f"{kept_label} input protocol: `{p.name}` ({p.description})."


def marked_name(row: Any) -> str:
    """A row's method name with the paper's marks: ``*`` ego status, ``†`` GT-derived command, ``?`` unknown."""
    p = INPUT_PROTOCOLS.get(row.get("input_protocol"))
    return f"{row['method']}{p.marks if p else '?'}"


def _failure_lines(table: pd.DataFrame) -> list[str]:
    """Under a table: per method with a parse rate, how many failed, why, and how they were scored."""
    from kept_lib.evaluation.failures import describe_failures

    if "parse_rate" not in table.columns:
        return []
    lines = []
    for m, r in table.drop_duplicates("method").set_index("method").iterrows():
        if pd.isna(r["parse_rate"]) and not r.get("n_failed", 0):
            continue
        fb = r.get("n_fallback_used")
        counts = {"n_samples": int(r["n_parsed"]) + int(r["n_failed"]), "n_parsed": int(r["n_parsed"]),
                  "parse_rate": None if pd.isna(r["parse_rate"]) else float(r["parse_rate"]),
                  "n_failed": int(r["n_failed"]), "failures_by_reason": json.loads(r["failures_by_reason"]),
                  "n_fallback_used": None if fb is None or pd.isna(fb) else int(fb)}
        lines.append(describe_failures(counts, str(r["failure_policy"]), str(m)))
    return lines


def table_markdown(table: pd.DataFrame, title: str = "") -> str:
    """Render the metric table like the paper's Table 2: one block per protocol, ``*`` marks ego status.

    The ``failed`` column and the lines under the table say how many predictions failed and how they were
    scored."""
    lines = [f"### {title}", ""] if title else []
    lines += [
        "| Protocol | Method | Inputs | L2 1s | L2 2s | L2 3s | L2 Avg | Col 1s | Col 2s | Col 3s | Col Avg | kept_obb Col Avg | n | failed |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for _, r in table.iterrows():
        vals = [_fmt(r[c]) for c in METRIC_COLUMNS]
        lines.append(f"| {r['protocol']} | {marked_name(r)} | {r.get('input_protocol') or '?'} | " + " | ".join(vals)
                     + f" | {_fmt(r.get('ColOBB_avg'))} | {int(r['n_samples'])} | {int(r.get('n_failed', 0))} |")
    lines += [""] + _failure_lines(table)
    lines += ["", "L2 in m, collision in % (per sample and step, BEV grid, GT-colliding steps excluded). "
              f"{MARKS_LEGEND}; `?` = unknown. Inputs: the row's input protocol (kept_lib/input_protocol.py). "
              "NoAvg: value at the horizon; TemAvg: mean of the 0.5 s steps up to the horizon. kept_obb: KEPT's own "
              "oriented-box collision (not a published metric)."]
    return "\n".join(lines) + "\n"


def table_document(table: pd.DataFrame, *, subset: str, provenance_md: str, n_evaluated: int, n_subset_clips: int,
                   n_predicted: int, kept_label: str, kept_protocol: str | None) -> str:
    """``table.md``: the title, what the result is (provenance), the sample-set counts and the metric table."""
    md = [f"# Evaluation on `{subset}`", "", provenance_md,
          f"Scored {n_evaluated} of {n_subset_clips} clips ({n_predicted} predicted); "
          f"failures and how they were scored are under the table.", "",
          input_protocol_line(kept_label, kept_protocol), "",
          table_markdown(table)]
    return "\n".join(md)


# ------------------------------------------------------------------------------------------ ablation table


def build_ablation_table(
    runs: list[dict],
    *,
    method: str = "KEPT",
    protocol: str = "uniad_noavg",
    columns: Iterable[str] = METRIC_COLUMNS,
) -> pd.DataFrame:
    """Paper-style ablation table (Tables 3-7) from several evaluate runs.

    Args:
        runs: one dict per ablation run: ``{"labels": {"Stage A": "✓", "Top-K": 2, ...}, "summary": <evaluate
            summary>}``, or ``"table": <table.parquet DataFrame>`` instead of ``"summary"``. Optional
            ``"extra": {"Avg. Inf. Time (s)": 7.36}`` columns are appended.
        method: the table row to take from each run (``"KEPT"``).
        protocol: the protocol (the paper's ablations use NoAvg only).
        columns: metric columns to keep.

    Returns:
        One row per run: the label columns, the metric columns (L2 in m, collision in %), ``n_failed``,
        ``parse_rate`` and ``failure_policy`` (how many predictions failed and how they were scored), then
        extras.

    Raises:
        ValueError: a run lacks labels, or the method/protocol is not in it.
    """
    cols = list(columns)
    rows = []
    for i, run in enumerate(runs):
        if "labels" not in run or not isinstance(run["labels"], dict):
            raise ValueError(f"runs[{i}]: needs a 'labels' dict naming the ablation value(s)")
        if "table" in run:
            t = pd.DataFrame(run["table"])
            sel = t[(t["method"] == method) & (t["protocol"] == protocol)]
            if sel.empty:
                raise ValueError(f"runs[{i}]: table has no row for method {method!r} under protocol {protocol!r}")
            metrics = sel.iloc[0].to_dict()
            failures = {k: metrics.get(k) for k in ("n_failed", "parse_rate", "failure_policy")}
        elif "summary" in run:
            try:
                metrics = run["summary"]["metrics"][protocol][method]
            except KeyError:
                raise ValueError(f"runs[{i}]: summary has no metrics[{protocol!r}][{method!r}]") from None
            failures = {k: run["summary"].get(k) for k in ("n_failed", "parse_rate", "failure_policy")}
        else:
            raise ValueError(f"runs[{i}]: needs 'summary' (evaluate summary) or 'table' (table.parquet)")
        row = dict(run["labels"])
        row.update({c: metrics.get(c, np.nan) for c in cols})
        # how many of the method's predictions failed and how they were scored, in every table
        row.update({k: (np.nan if v is None else v) for k, v in failures.items() if k != "failure_policy"})
        row["failure_policy"] = failures["failure_policy"] if failures["failure_policy"] is not None else "–"
        row.update(run.get("extra", {}))
        rows.append(row)
    return pd.DataFrame(rows)

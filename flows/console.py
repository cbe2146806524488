"""What `kept run` and `kept ablate` print by default: one line per stage, then the headline and the result.

The stage lines, and ``say`` for any other progress line, are the executor's (kept_lib/engine/execute.py:
``stage_line``, ``report_stage``, ``stage_lines_off``, ``say``), so every backend prints the same ones; this
module adds what the commands print after them. Prefect's own log lines ("Finished in state ...", server start and stop) and third-party warnings are
hidden unless ``-v`` (``flows.prefect_env.configure_prefect_env``); they still reach the Prefect API, so the
UI keeps every log. This module imports no Prefect, so a fully stored run that never starts Prefect prints
the same lines.
"""

from __future__ import annotations

from typing import Any

# Files that stand for an artifact's result, best first: what the last line of a run names.
RESULT_FILES = ("report.html", "table.md")


def status_counts(stages: dict[str, dict[str, Any]]) -> str:
    """``"2 computed, 11 reused"``: how many stages ended in each status, in first-seen order."""
    counts: dict[str, int] = {}
    for ref in stages.values():
        counts[ref["status"]] = counts.get(ref["status"], 0) + 1
    return ", ".join(f"{n} {status}" for status, n in counts.items()) or "no stages"


def headline(summary: dict[str, Any], limit: int = 4) -> str:
    """The summary's headline numbers: KEPT's own metrics (``kept_*``) if it has any, else its first scalars.

    >>> headline({"kept_uniad_noavg_L2_avg": 5.651, "n": 3, "methods": ["KEPT"]})
    'kept_uniad_noavg_L2_avg 5.651'
    >>> headline({"kept_kept_authors_L2_avg": 2.9, "kept_stp3_temavg_L2_avg": 1.8, "kept_uniad_noavg_L2_avg": 3.0}, 2)
    'kept_uniad_noavg_L2_avg 3, kept_stp3_temavg_L2_avg 1.8'
    """
    scalars = {k: v for k, v in summary.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    own = {k: v for k, v in scalars.items() if k.startswith("kept_") and not k.endswith("_latency_s_mean")}
    # the published protocols first (the manifest's summary is sorted, which would put kept_authors first)
    rank = {"uniad_noavg": 0, "stp3_temavg": 1, "vad_temavg": 2}
    order = sorted(own, key=lambda k: (next((r for p, r in rank.items() if f"kept_{p}_" in k), len(rank)), k))
    chosen = [(k, own[k]) for k in order][:limit] if own else list(scalars.items())[:limit]
    return ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in chosen)


def result_path(artifact_dir: Any, files: dict[str, Any]) -> str:
    """The file that is an artifact's result (its report, else its table), else the artifact folder."""
    for name in RESULT_FILES:
        if name in files:
            return str(artifact_dir / name)
    return str(artifact_dir)

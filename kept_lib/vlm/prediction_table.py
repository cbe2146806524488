"""``predictions.parquet``, the predict stage's output: its row, its schema, its writer and its summary.

Every clip gets a row: a failed parse is never dropped; it is counted by reason and, by config, left as
a failure (pred null) or given the ``constant_velocity_last_displacement`` fallback (``fallback_used``).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

PREDICTIONS_FILE = "predictions.parquet"


def predictions_schema():
    """Explicit pyarrow schema of predictions.parquet (docs/contracts.md, plus ``exemplar_ids``)."""
    import pyarrow as pa

    # Variable-size lists (always 6 values when not null): pyarrow cannot read back null entries of a
    # fixed-size list column from Parquet.
    f64_6 = pa.list_(pa.float64())
    return pa.schema(
        [
            pa.field("clip_id", pa.string(), nullable=False),
            pa.field("raw_text", pa.string(), nullable=False),
            pa.field("parsed", pa.bool_(), nullable=False),
            pa.field("failure_reason", pa.string(), nullable=True),  # null when parsed
            pa.field("pred_x", f64_6, nullable=True),  # m, t0 ego frame; null when failed without fallback
            pa.field("pred_y", f64_6, nullable=True),
            pa.field("pred_speed", f64_6, nullable=True),  # m/s
            pa.field("fallback_used", pa.bool_(), nullable=False),
            pa.field("prompt_tokens", pa.int64(), nullable=False),
            pa.field("generated_tokens", pa.int64(), nullable=False),
            pa.field("exemplar_ids", pa.list_(pa.string()), nullable=False),  # the K kb clips in the prompt
        ]
    )


@dataclass
class PredictionRow:
    """One row of predictions.parquet (the fields of ``predictions_schema``, in its order, plus ``latency_s``)."""

    clip_id: str
    raw_text: str
    parsed: bool
    failure_reason: str | None
    pred_x: list[float] | None
    pred_y: list[float] | None
    pred_speed: list[float] | None
    fallback_used: bool
    prompt_tokens: int
    generated_tokens: int
    latency_s: float  # amortised batch wall time / batch size: summarised, never written (a timing is no content)
    exemplar_ids: list[str]


def write_predictions(rows: Sequence[PredictionRow], path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = predictions_schema()
    cols = {f.name: [getattr(r, f.name) for r in rows] for f in schema}
    table = pa.Table.from_pydict(cols, schema=schema)
    pq.write_table(table, path)


def summarize_predictions(rows: Sequence[PredictionRow], wall_s: float, gen_time_s: float) -> dict[str, Any]:
    """Parse rate, failures by reason, fallbacks, throughput and token / latency means of a run's rows."""
    n = len(rows)
    reasons = Counter(r.failure_reason for r in rows if not r.parsed)
    gen_tokens = sum(r.generated_tokens for r in rows)
    return {
        "n_clips": n,
        "parsed": sum(r.parsed for r in rows),
        "parse_rate": (sum(r.parsed for r in rows) / n) if n else None,
        "failures": n - sum(r.parsed for r in rows),
        "failures_by_reason": dict(sorted(reasons.items())),
        "fallbacks": sum(r.fallback_used for r in rows),
        "left_as_failure": sum((not r.parsed) and (not r.fallback_used) for r in rows),
        "wall_s": wall_s,
        "generate_s": gen_time_s,
        "samples_per_s": (n / wall_s) if wall_s > 0 else None,
        "generated_tokens_per_s": (gen_tokens / gen_time_s) if gen_time_s > 0 else None,
        "prompt_tokens_mean": float(np.mean([r.prompt_tokens for r in rows])) if n else None,
        "generated_tokens_mean": float(np.mean([r.generated_tokens for r in rows])) if n else None,
        "latency_s_mean": float(np.mean([r.latency_s for r in rows])) if n else None,
    }

"""Ablation studies (paper Tables 3–7) as named lists of config variants, and their result artifact.

An ablation is a set of pipeline runs that differ by a few overrides. Because every artifact key is
derived from code + config + parents, each variant recomputes only the stages its overrides reach
(``predict.top_k=0`` recomputes predict and evaluate; ``encoder.model.variant=spatial_only`` everything
from the encoder down) and reuses the rest. The result is itself an artifact (``ablation/<key>``) whose
parents are the variants' evaluate artifacts, so ``kept lineage ablation`` shows where each row came from.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from kept_lib.codeversion import code_version
from kept_lib.store import ArtifactStore, artifact_key


@dataclass(frozen=True)
class Variant:
    labels: dict[str, Any]  # the table's label columns for this run
    overrides: tuple[str, ...]  # key=value overrides on top of the base config


def variants(name: str, backbones: list[str] | None = None, strategies: list[str] | None = None) -> list[Variant]:
    """The variants of a named ablation.

    Args:
        name: ``stages`` (Table 3), ``top_k`` (Table 4), ``retrieval`` (Table 5), ``encoder`` (Table 6),
            ``backbones`` (Table 7).
        backbones: local model directories for ``backbones`` (``vlm.model`` values; "tiny" allowed).
        strategies: retrieval strategies for ``retrieval`` (default: all four).
    """
    if name == "stages":
        on, off = "✓", "✗"
        return [
            Variant({"Stage A": on, "Stage B": on}, ()),
            Variant({"Stage A": off, "Stage B": on}, ("stage_a.enabled=false",)),
            Variant({"Stage A": on, "Stage B": off}, ("stage_b.enabled=false",)),
            Variant({"Stage A": off, "Stage B": off}, ("stage_a.enabled=false", "stage_b.enabled=false")),
        ]
    if name == "top_k":
        # Inference-time K; Stage C keeps its training K (as in the paper's Table 4).
        return [Variant({"Top-K": k}, (f"predict.top_k={k}",)) for k in range(5)]
    if name == "encoder":
        return [
            Variant({"Encoder": v}, (f"encoder.model.variant={v}",)) for v in ("spatial_only", "frequency_only", "full")
        ]
    if name == "retrieval":
        names = strategies or ["exact", "kmeans", "hnsw", "kmeans_hnsw"]
        return [Variant({"Retrieval": s}, (f"kb.strategy={s}",)) for s in names]
    if name == "backbones":
        if not backbones:
            raise ValueError("the backbones ablation needs a list of local model paths (vlm.model values)")
        return [Variant({"Backbone": Path(b).name or b}, (f"vlm.model={b}",)) for b in backbones]
    raise ValueError(f"unknown ablation {name!r}; choose stages, top_k, retrieval, encoder or backbones")


def markdown_table(table: pd.DataFrame) -> str:
    """A plain Markdown table (floats to 3 decimals)."""

    def cell(v: Any) -> str:
        return f"{v:.3f}" if isinstance(v, float) else str(v)

    head = "| " + " | ".join(map(str, table.columns)) + " |"
    rule = "|" + "---|" * len(table.columns)
    body = ["| " + " | ".join(cell(v) for v in row) + " |" for row in table.itertuples(index=False)]
    return "\n".join([head, rule, *body])


ABLATIONS = ("stages", "top_k", "retrieval", "encoder", "backbones")


def write_ablation(store: ArtifactStore, name: str, runs: list[dict[str, Any]]) -> tuple[Path, str]:
    """Build the ablation table from finished runs and store it as an ``ablation`` artifact.

    Args:
        store: the artifact store.
        name: the ablation's name.
        runs: one dict per variant: ``{"labels": {...}, "evaluate": key, "extra": {...}}``.

    Returns:
        (artifact folder, status).
    """
    from kept_lib.evaluation.stage import build_ablation_table

    parents = {f"evaluate#{i}": r["evaluate"] for i, r in enumerate(runs)}
    labels = [r["labels"] for r in runs]
    version, modules = code_version(__name__)
    key = artifact_key("ablation", version, {"name": name, "labels": labels}, parents)

    def build(out_dir: Path, _ckpt: Path) -> dict[str, Any]:
        rows = []
        for r in runs:
            summary = store.view("evaluate", r["evaluate"]).summary
            rows.append({"labels": r["labels"], "summary": summary, "extra": r.get("extra", {})})
        tables = []
        for protocol in ("uniad_noavg", "stp3_temavg"):
            try:
                t = build_ablation_table(rows, protocol=protocol)
            except ValueError:
                continue
            t.insert(0, "protocol", protocol)
            tables.append(t)
        table = pd.concat(tables, ignore_index=True)
        table.to_parquet(out_dir / "table.parquet", index=False)
        (out_dir / "table.md").write_text(f"## Ablation: {name}\n\n" + markdown_table(table) + "\n")
        return {"name": name, "variants": len(runs), "rows": len(table)}

    fields = {"parents": parents, "config": {"name": name, "labels": labels}, "code_version": version,
              "code_modules": modules, "entry": f"{__name__}:write_ablation"}
    view, status = store.compute("ablation", key, build, fields)
    return view.path, status

"""Ablation studies (paper Tables 3–7) as named lists of config variants, and their result artifact.

An ablation is a set of pipeline runs that differ by a few overrides. Because every artifact key is
derived from code + config + parents, each variant recomputes only the stages its overrides reach
(``predict.top_k=0`` recomputes predict and evaluate; ``retrieve.strategy=exact`` retrieve and what reads
it, reusing the kb's embeddings and indices; ``encoder.model.variant=spatial_only`` everything from the
encoder down) and reuses the rest. The variant lists are the config section ``ablations``
(``AblationsConfig``), which no stage declares, so it is in no artifact key. The result is itself an
artifact (``ablation/<key>``) whose parents are the variants' evaluate artifacts, so
``kept lineage ablation`` shows where each row came from.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from kept_lib.engine.codeversion import code_version
from kept_lib.engine.config_loading import ConfigError
from kept_lib.kb.config import MAX_TOP_K, STRATEGIES, Strategy
from kept_lib.engine.artifact_keys import artifact_key
from kept_lib.engine.store import ArtifactStore
from kept_lib.video_encoder.config import TFSFModelConfig

ABLATIONS = ("stages", "top_k", "retrieval", "encoder", "backbones")
#: ``encoder.model.variant`` values, taken from the encoder's own config so the two cannot drift apart.
EncoderVariant = TFSFModelConfig.model_fields["variant"].annotation
PROTOCOLS = ("uniad_noavg", "stp3_temavg")  # the evaluate protocols a table has rows for


class AblationsConfig(BaseModel):
    """What each ``kept ablate NAME`` varies (section ``ablations``; in no stage's key, so editing it reuses every artifact)."""

    model_config = ConfigDict(extra="forbid")

    top_ks: list[int] = Field(default_factory=lambda: [0, 1, 2, 3, 4])  # predict.top_k per `top_k` variant (Table 4); each <= retrieve.top_k
    top_k_training: Literal["fixed", "matched"] = "fixed"  # `top_k` variants: "fixed" keeps Stage C's training K (stage_c.top_k; the paper's Table 4) and varies predict.top_k only; "matched" trains Stage C at each K too (stage_c.top_k=K: Stage C, predict and evaluate recomputed per K)
    encoder_variants: list[EncoderVariant] = Field(
        default_factory=lambda: ["spatial_only", "frequency_only", "full"]
    )  # encoder.model.variant per `encoder` variant (Table 6)
    retrieval_strategies: list[Strategy] = Field(
        default_factory=lambda: list(STRATEGIES)
    )  # retrieve.strategy per `retrieval` variant (Table 5); each must be kb.strategy or in kb.ablation_strategies
    backbones: list[str] = Field(
        default_factory=list
    )  # vlm.model per `backbones` variant (Table 7): "tiny" or local checkpoint dirs, never downloaded; `--backbone DIR` replaces it

    @field_validator("top_ks")
    @classmethod
    def _top_ks(cls, v: list[int]) -> list[int]:
        if any(not 0 <= k <= MAX_TOP_K for k in v):
            raise ValueError(f"top_ks must be in 0..{MAX_TOP_K} (predict.top_k values), got {v}")
        return v

    @field_validator("backbones")
    @classmethod
    def _backbones(cls, v: list[str]) -> list[str]:
        if any(not b.strip() for b in v):
            raise ValueError(f"backbones must be 'tiny' or local model directories, got an empty entry in {v}")
        return v

    @field_validator("top_ks", "encoder_variants", "retrieval_strategies", "backbones")
    @classmethod
    def _unique(cls, v: list, info) -> list:
        if len(set(v)) != len(v):
            raise ValueError(f"{info.field_name} has duplicates (two identical rows): {v}")
        return v


@dataclass(frozen=True)
class Variant:
    labels: dict[str, Any]  # the table's label columns for this run
    overrides: tuple[str, ...]  # key=value overrides on top of the base config


def _listed(values: list, field: str) -> list:
    if not values:
        raise ConfigError(f"ablations.{field} is empty: the ablation has no variants")
    return values


def _backbone_labels(paths: list[str]) -> list[str]:
    """Folder names ("Qwen2-VL-2B-Instruct"), or the paths themselves when two folders share a name."""
    names = [Path(p).name or p for p in paths]
    return names if len(set(names)) == len(names) else list(paths)


def variants(name: str, settings: AblationsConfig | None = None) -> list[Variant]:
    """The variants of a named ablation.

    Args:
        name: ``stages`` (Table 3), ``top_k`` (Table 4), ``retrieval`` (Table 5), ``encoder`` (Table 6),
            ``backbones`` (Table 7).
        settings: the ``ablations`` section (the lists to sweep); default: its class defaults.

    Raises:
        ConfigError: an unknown ablation, or an empty list (``backbones`` is empty by default: the local
            checkpoints must be named).
    """
    s = settings or AblationsConfig()
    if name == "stages":
        on, off = "✓", "✗"
        return [
            Variant({"Stage A": on, "Stage B": on}, ()),
            Variant({"Stage A": off, "Stage B": on}, ("stage_a.enabled=false",)),
            Variant({"Stage A": on, "Stage B": off}, ("stage_b.enabled=false",)),
            Variant({"Stage A": off, "Stage B": off}, ("stage_a.enabled=false", "stage_b.enabled=false")),
        ]
    if name == "top_k":
        # Inference-time K; Stage C keeps its training K (as in the paper's Table 4), or, matched, is trained
        # with the exemplars it is run with. ablation_variants writes the training K beside each row.
        matched = s.top_k_training == "matched"
        return [Variant({"Top-K": k}, ((f"stage_c.top_k={k}",) if matched else ()) + (f"predict.top_k={k}",))
                for k in _listed(s.top_ks, "top_ks")]
    if name == "encoder":
        return [Variant({"Encoder": v}, (f"encoder.model.variant={v}",))
                for v in _listed(s.encoder_variants, "encoder_variants")]
    if name == "retrieval":
        # retrieve.strategy, not kb.strategy: the kb artifact (embeddings + every index) is reused.
        return [Variant({"Retrieval": st}, (f"retrieve.strategy={st}",))
                for st in _listed(s.retrieval_strategies, "retrieval_strategies")]
    if name == "backbones":
        if not s.backbones:
            raise ConfigError("the backbones ablation needs local model directories (vlm.model values): set "
                              "ablations.backbones in a config file, or pass --backbone DIR per checkpoint")
        # JSON-quoted, so a path is one YAML string whatever characters it holds
        return [Variant({"Backbone": label}, (f"vlm.model={json.dumps(path)}",))
                for label, path in zip(_backbone_labels(s.backbones), s.backbones)]
    raise ConfigError(f"unknown ablation {name!r}; choose {', '.join(ABLATIONS)}")


def ablation_variants(name: str, cfg: Any) -> list[Variant]:
    """``variants(name, cfg.ablations)``, checked against the rest of the resolved pipeline config.

    Args:
        name: the ablation.
        cfg: the base ``PipelineConfig`` (sections ``ablations``, ``kb``, ``retrieve``).

    Raises:
        ConfigError: what ``variants`` raises; a retrieval strategy the kb stage does not build; a retrieval
            ablation without the retrieve benchmark (its latency/recall columns); a Top-K above retrieve.top_k.
    """
    found = variants(name, cfg.ablations)
    if name == "retrieval":
        built = {cfg.kb.strategy, *cfg.kb.ablation_strategies}
        missing = [s for s in cfg.ablations.retrieval_strategies if s not in built]
        if missing:
            raise ConfigError(f"ablations.retrieval_strategies {missing} are not built by the kb stage (kb.strategy "
                              f"{cfg.kb.strategy!r}, kb.ablation_strategies {cfg.kb.ablation_strategies}); add them "
                              "to kb.ablation_strategies")
        if not cfg.retrieve.bench:
            raise ConfigError("the retrieval ablation reports each strategy's latency and recall from the retrieve "
                              "stage's benchmark: set retrieve.bench=true")
    if name == "top_k":
        too_many = [k for k in cfg.ablations.top_ks if k > cfg.retrieve.top_k]
        if too_many:
            raise ConfigError(f"ablations.top_ks {too_many} exceed retrieve.top_k={cfg.retrieve.top_k} "
                              "(the neighbours stored per clip)")
        matched = cfg.ablations.top_k_training == "matched"  # every row says which K its Stage C was trained with
        found = [Variant({**v.labels, "Stage C Top-K": v.labels["Top-K"] if matched else cfg.stage_c.top_k}, v.overrides)
                 for v in found]
    return found


def markdown_table(table) -> str:
    """A plain Markdown table of a DataFrame (floats to 3 decimals)."""

    def cell(v: Any) -> str:
        return f"{v:.3f}" if isinstance(v, float) else str(v)

    head = "| " + " | ".join(map(str, table.columns)) + " |"
    rule = "|" + "---|" * len(table.columns)
    body = ["| " + " | ".join(cell(v) for v in row) + " |" for row in table.itertuples(index=False)]
    return "\n".join([head, rule, *body])


def _number(v: Any) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan


def variant_extras(store: ArtifactStore, name: str, labels: dict[str, Any], stage_keys: dict[str, str]) -> dict[str, Any]:
    """The columns beside the metrics, as in the paper's tables, from the variant's own artifacts.

    Every variant gets the predict stage's mean latency per sample ("Avg. Inf. Time (s)"); a retrieval
    variant also the retrieve benchmark's p50 latency and recall@k of the strategy that answered
    (averaged over ``retrieve.bench_top_ks``).

    Raises:
        RuntimeError: the retrieve artifact was answered by another strategy than the variant names, or
            has no benchmark row for it (a row must never be mislabelled).
    """
    extra = {"Avg. Inf. Time (s)": _number(store.view("predict", stage_keys["predict"]).summary.get("latency_s_mean"))}
    if name == "retrieval":
        key = stage_keys["retrieve"]
        summary = store.view("retrieve", key).summary
        strategy = summary.get("strategy")
        if strategy != labels["Retrieval"]:
            raise RuntimeError(f"retrieve/{key[:12]} was answered by {strategy!r}, not the variant's {labels['Retrieval']!r}")
        bench = (summary.get("latency") or {}).get(strategy)
        if bench is None:
            raise RuntimeError(f"retrieve/{key[:12]} has no latency benchmark for {strategy!r} (retrieve.bench is off?)")
        extra["Retrieval p50 (µs)"] = _number(bench.get("p50_us"))
        extra["Recall@k"] = _number(bench.get("recall_mean"))
    return extra


def write_ablation(store: ArtifactStore, name: str, runs: list[dict[str, Any]]) -> tuple[Path, str]:
    """Build the ablation table from finished runs and store it as an ``ablation`` artifact.

    Args:
        store: the artifact store.
        name: the ablation's name.
        runs: one dict per variant: ``{"labels": {...}, "stages": {stage: key}}`` (the pipeline run's keys;
            evaluate and predict, and retrieve for the retrieval ablation, are read).

    Returns:
        (artifact folder, status). The folder holds ``table.parquet`` and ``table.md``: one row per variant
        per protocol (UniAD NoAvg, ST-P3 TemAvg): protocol, labels, metrics of KEPT, extras.
    """
    import pandas as pd

    from kept_lib.evaluation.tables import build_ablation_table

    parents = {f"evaluate#{i}": r["stages"]["evaluate"] for i, r in enumerate(runs)}
    labels = [r["labels"] for r in runs]
    version, modules = code_version(__name__)
    key = artifact_key("ablation", version, {"name": name, "labels": labels}, parents)

    def build(out_dir: Path, _ckpt: Path) -> dict[str, Any]:
        summaries = [store.view("evaluate", r["stages"]["evaluate"]).summary for r in runs]
        # Every results table names the input protocol (kept_lib/input_protocol.py) of the KEPT row it shows.
        rows = [{"labels": r["labels"], "summary": s,
                 "extra": {**variant_extras(store, name, r["labels"], r["stages"]),
                           "Input protocol": s.get("kept_input_protocol") or "?"}} for r, s in zip(runs, summaries)]
        tables = []
        for protocol in PROTOCOLS:
            try:
                t = build_ablation_table(rows, protocol=protocol)
            except ValueError:  # an evaluate config without this protocol
                continue
            t.insert(0, "protocol", protocol)
            tables.append(t)
        if not tables:
            raise RuntimeError(f"no evaluate artifact of ablation {name!r} has KEPT metrics under {PROTOCOLS}")
        table = pd.concat(tables, ignore_index=True)
        table.to_parquet(out_dir / "table.parquet", index=False)
        (out_dir / "table.md").write_text(f"## Ablation: {name}\n\n" + markdown_table(table) + "\n", encoding="utf-8")
        return {"name": name, "variants": len(runs), "rows": len(table), "protocols": [t["protocol"].iloc[0] for t in tables],
                "input_protocols": sorted({r["extra"]["Input protocol"] for r in rows})}

    fields = {"parents": parents, "config": {"name": name, "labels": labels}, "code_version": version,
              "code_modules": modules, "entry": f"{__name__}:write_ablation"}
    view, status = store.compute("ablation", key, build, fields)
    return view.path, status

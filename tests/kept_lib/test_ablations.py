"""Ablation variant lists, the `ablations` config section, and which stage keys each variant changes."""

from __future__ import annotations

import functools
import math
from pathlib import Path

import pandas as pd
import pytest
from pydantic import ValidationError

from kept_lib.ablations import AblationsConfig, ablation_variants, markdown_table, variants, write_ablation
from kept_lib.config import PipelineConfig
from kept_lib.engine.config_loading import ConfigError, load_config, parse_override
from kept_lib.pipeline import KEPT

STAGES = KEPT.graph
from kept_lib.engine.dag import plan
from kept_lib.engine.store import ArtifactStore

REPO = Path(__file__).parents[2]
SMOKE = REPO / "tests" / "assets" / "smoke.yaml"


@pytest.fixture
def frozen_code(monkeypatch):
    """Hash each stage's sources once per test: the key comparisons below are about config, and a source
    edited while the test runs must not show up as a changed key (hashing also dominates planning time)."""
    import kept_lib.engine.dag

    monkeypatch.setattr(kept_lib.engine.dag, "code_version", functools.lru_cache(kept_lib.engine.dag.code_version))


def test_default_variants_cover_the_paper_tables():
    assert len(variants("stages")) == 4
    assert [v.overrides for v in variants("top_k")] == [(f"predict.top_k={k}",) for k in range(5)]
    assert [v.labels["Encoder"] for v in variants("encoder")] == ["spatial_only", "frequency_only", "full"]
    assert [v.overrides for v in variants("retrieval")] == [
        (f"retrieve.strategy={s}",) for s in ("exact", "kmeans", "hnsw", "kmeans_hnsw")
    ]
    with pytest.raises(ConfigError, match=r"ablations\.backbones.*--backbone"):
        variants("backbones")  # no default list: local checkpoints must be named
    with pytest.raises(ValueError, match="unknown ablation"):
        variants("colour")


def test_variants_follow_the_config_lists():
    settings = AblationsConfig(top_ks=[0, 2], encoder_variants=["full"], retrieval_strategies=["hnsw"],
                               backbones=["/m/Qwen2-VL-2B", "tiny"])
    assert [v.labels for v in variants("top_k", settings)] == [{"Top-K": 0}, {"Top-K": 2}]
    assert [v.labels for v in variants("encoder", settings)] == [{"Encoder": "full"}]
    assert [v.labels for v in variants("retrieval", settings)] == [{"Retrieval": "hnsw"}]
    assert [v.labels for v in variants("backbones", settings)] == [{"Backbone": "Qwen2-VL-2B"}, {"Backbone": "tiny"}]
    with pytest.raises(ConfigError, match=r"ablations\.top_ks is empty"):
        variants("top_k", AblationsConfig(top_ks=[]))


@pytest.mark.parametrize("path", ["/m/Qwen2-VL-2B", "/data/my models/a: b #1", "tiny"])
def test_backbone_override_parses_back_to_the_exact_path(path):
    (override,) = variants("backbones", AblationsConfig(backbones=[path]))[0].overrides
    assert parse_override(override) == (["vlm", "model"], path)


def test_backbones_sharing_a_folder_name_are_labelled_by_path():
    labels = [v.labels["Backbone"] for v in variants("backbones", AblationsConfig(backbones=["/a/model", "/b/model"]))]
    assert labels == ["/a/model", "/b/model"]


@pytest.mark.parametrize(
    ("fields", "field"),
    [({"top_ks": [0, 6]}, "top_ks"), ({"top_ks": [1, 1]}, "top_ks"), ({"encoder_variants": ["rgb"]}, "encoder_variants"),
     ({"retrieval_strategies": ["faiss"]}, "retrieval_strategies"), ({"backbones": ["a", "a"]}, "backbones"),
     ({"backbones": [" "]}, "backbones"), ({"colour": []}, "colour")],
)
def test_config_section_rejects_bad_lists_naming_the_field(fields, field):
    with pytest.raises(ValidationError, match=field):
        AblationsConfig(**fields)


def test_config_section_from_yaml_and_overrides(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("ablations:\n  backbones: [/m/A, /m/B]\n  top_ks: [0, 2]\n")
    cfg = load_config(PipelineConfig, [f], ["ablations.retrieval_strategies=[exact]"])
    assert cfg.ablations.backbones == ["/m/A", "/m/B"] and cfg.ablations.top_ks == [0, 2]
    assert cfg.ablations.retrieval_strategies == ["exact"]
    assert cfg.ablations.encoder_variants == AblationsConfig().encoder_variants


def test_the_ablations_section_is_in_no_stage_key(frozen_code):
    assert all("ablations" not in spec.sections for spec in STAGES.stages)
    base = load_config(PipelineConfig, [SMOKE])
    edited = load_config(PipelineConfig, [SMOKE], ["ablations.top_ks=[3]", "ablations.backbones=[/m/x]",
                                                   "ablations.retrieval_strategies=[exact]",
                                                   "ablations.encoder_variants=[full]"])
    assert {s.name: s.key for s in plan(STAGES, base).stages} == {s.name: s.key for s in plan(STAGES, edited).stages}


def _changed_keys(base_overrides: list[str], variant) -> tuple[set[str], set[str]]:
    """(stages whose key the variant changes, stages it switches off) against the base config."""
    base = {s.name: s.key for s in plan(STAGES, load_config(PipelineConfig, [SMOKE], base_overrides)).stages}
    cfg = load_config(PipelineConfig, [SMOKE], [*base_overrides, *variant.overrides])
    keys = {s.name: s.key for s in plan(STAGES, cfg).stages}
    return {n for n, k in keys.items() if base.get(n) != k}, set(base) - set(keys)


LORA_AND_BELOW = {"stage_c", "predict", "evaluate"}
RETRIEVE_AND_BELOW = {"retrieve", "stage_c", "predict", "baselines", "evaluate"}


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("stages", [(set(), set()), ({"stage_b"} | LORA_AND_BELOW, {"stage_a"}), (LORA_AND_BELOW, {"stage_b"}),
                    (LORA_AND_BELOW, {"stage_a", "stage_b"})]),
        # a variant equal to the base (the smoke config's predict.top_k=1, encoder variant full) reuses everything
        ("top_k", [({"predict", "evaluate"}, set())] + [(set(), set())] + [({"predict", "evaluate"}, set())] * 3),
        # matched: Stage C retrained at each K but the base's (the smoke config trains and runs at K = 1)
        ("top_k_matched", [(LORA_AND_BELOW, set())] + [(set(), set())] + [(LORA_AND_BELOW, set())] * 3),
        # the kb artifact (embeddings and every index) is shared by all four strategies
        ("retrieval", [(RETRIEVE_AND_BELOW, set())] * 4),
        ("encoder", [({"encoder", "kb"} | RETRIEVE_AND_BELOW, set())] * 2 + [(set(), set())]),
        # a local checkpoint is never pretrained: the variants switch the tiny backbone's pretrain off
        ("backbones", [({"backbone", "stage_a", "stage_b"} | LORA_AND_BELOW, {"pretrain"})] * 2),
    ],
)
def test_each_variant_changes_exactly_the_keys_its_overrides_reach(frozen_code, name, expected):
    # the base: the smoke config, with the lists the variants need (its kb builds every strategy)
    base = ["kb.ablation_strategies=[exact, kmeans, hnsw, kmeans_hnsw]", "retrieve.bench=true",
            "ablations.backbones=[/m/Qwen2-VL-2B, /m/Qwen2.5-VL-3B]"]
    if name == "top_k_matched":
        name, base = "top_k", [*base, "ablations.top_k_training=matched"]
    cfg = load_config(PipelineConfig, [SMOKE], base)
    assert [_changed_keys(base, v) for v in ablation_variants(name, cfg)] == expected


def test_top_k_rows_name_the_k_stage_c_was_trained_with():
    fixed = ablation_variants("top_k", load_config(PipelineConfig, [SMOKE], ["ablations.top_ks=[0, 2]"]))
    assert [v.labels for v in fixed] == [{"Top-K": 0, "Stage C Top-K": 1}, {"Top-K": 2, "Stage C Top-K": 1}]
    matched = ablation_variants("top_k", load_config(PipelineConfig, [SMOKE], ["ablations.top_ks=[0, 2]",
                                                                               "ablations.top_k_training=matched"]))
    assert [v.labels for v in matched] == [{"Top-K": 0, "Stage C Top-K": 0}, {"Top-K": 2, "Stage C Top-K": 2}]
    assert matched[1].overrides == ("stage_c.top_k=2", "predict.top_k=2")


def test_ablation_variants_checks_the_rest_of_the_config():
    smoke = load_config(PipelineConfig, [SMOKE])  # kb.ablation_strategies: [], retrieve.bench: false
    with pytest.raises(ConfigError, match=r"\['exact', 'kmeans', 'hnsw'\].*kb\.ablation_strategies"):
        ablation_variants("retrieval", smoke)
    only_main = load_config(PipelineConfig, [SMOKE], ["ablations.retrieval_strategies=[kmeans_hnsw]"])
    with pytest.raises(ConfigError, match=r"retrieve\.bench=true"):
        ablation_variants("retrieval", only_main)
    few = load_config(PipelineConfig, [SMOKE], ["retrieve.top_k=2"])
    with pytest.raises(ConfigError, match=r"\[3, 4\] exceed retrieve\.top_k=2"):
        ablation_variants("top_k", few)


def _fake_artifact(store: ArtifactStore, stage: str, key: str, summary: dict) -> str:
    store.compute(stage, key, lambda out, _ckpt: summary, {"parents": {}, "config": {}})
    return key


def _evaluate_summary(l2: float) -> dict:
    metrics = {f"L2_{t}": l2 for t in ("1s", "2s", "3s", "avg")} | {f"Col_{t}": 0.5 for t in ("1s", "2s", "3s", "avg")}
    return {"metrics": {"uniad_noavg": {"KEPT": metrics}, "stp3_temavg": {"KEPT": metrics}},
            "kept_input_protocol": "paper_ego"}


def test_write_ablation_table_rows_and_retrieval_columns(tmp_path):
    store = ArtifactStore(tmp_path)
    runs = []
    for i, strategy in enumerate(("exact", "hnsw")):
        runs.append({"labels": {"Retrieval": strategy}, "stages": {
            "evaluate": _fake_artifact(store, "evaluate", f"e{i}", _evaluate_summary(1.0 + i)),
            "predict": _fake_artifact(store, "predict", f"p{i}", {"latency_s_mean": 0.25}),
            "retrieve": _fake_artifact(store, "retrieve", f"r{i}", {"strategy": strategy, "latency": {
                "exact": {"p50_us": 100.0, "recall_mean": 1.0}, "hnsw": {"p50_us": 9.0, "recall_mean": 0.95}}}),
        }})
    path, status = write_ablation(store, "retrieval", runs)
    table = pd.read_parquet(path / "table.parquet")
    assert status == "computed" and len(table) == 4  # 2 variants x 2 protocols
    exact, hnsw = (table[(table.protocol == "uniad_noavg") & (table.Retrieval == s)].iloc[0] for s in ("exact", "hnsw"))
    assert (exact["Retrieval p50 (µs)"], exact["Recall@k"], exact["L2_avg"]) == (100.0, 1.0, 1.0)
    assert (hnsw["Retrieval p50 (µs)"], hnsw["Recall@k"], hnsw["L2_avg"]) == (9.0, 0.95, 2.0)
    assert (table["Avg. Inf. Time (s)"] == 0.25).all()
    assert (table["Input protocol"] == "paper_ego").all() and "paper_ego" in (path / "table.md").read_text()
    assert write_ablation(store, "retrieval", runs) == (path, "reused")

    runs[1]["labels"] = {"Retrieval": "kmeans"}  # the retrieve artifact says hnsw answered: never mislabel a row
    with pytest.raises(RuntimeError, match="answered by 'hnsw'"):
        write_ablation(store, "retrieval", runs)


def test_write_ablation_without_predict_latency_keeps_the_row(tmp_path):
    store = ArtifactStore(tmp_path)
    runs = [{"labels": {"Top-K": 0}, "stages": {"evaluate": _fake_artifact(store, "evaluate", "e", _evaluate_summary(1.5)),
                                               "predict": _fake_artifact(store, "predict", "p", {"latency_s_mean": None})}}]
    table = pd.read_parquet(write_ablation(store, "top_k", runs)[0] / "table.parquet")
    assert list(table.protocol) == ["uniad_noavg", "stp3_temavg"] and math.isnan(table["Avg. Inf. Time (s)"].iloc[0])


def test_markdown_table():
    md = markdown_table(pd.DataFrame({"Top-K": [0, 2], "L2_avg": [1.23456, 0.5]}))
    assert md.splitlines() == ["| Top-K | L2_avg |", "|---|---|", "| 0 | 1.235 |", "| 2 | 0.500 |"]

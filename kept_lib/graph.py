"""The KEPT stage graph (docs/contracts.md has the files each stage writes).

Read top to bottom it is the DAG of DESIGN.md. Parents that depend on the config implement the paper's
Table 3 ablations: with Stage A off, Stage B starts from the backbone; with Stage B off, Stage C starts
from Stage A (or the backbone); only the affected artifacts' keys change.
"""

from __future__ import annotations

from pathlib import Path

from kept_lib.config import PipelineConfig
from kept_lib.pipeline import PipelineDefinition, StageGraph, StageSpec


def _model_before_stage_b(cfg: PipelineConfig) -> str:
    return "stage_a" if cfg.stage_a.enabled else "backbone"


def _model_before_stage_c(cfg: PipelineConfig) -> str:
    return "stage_b" if cfg.stage_b.enabled else _model_before_stage_b(cfg)


STAGES = StageGraph(
    (
        StageSpec("dataset", "kept_lib.dataset.stage:run_dataset_stage", ("dataset",),
                  description="synthetic nuScenes-format world, or a checked nuScenes dataroot"),
        StageSpec("split", "kept_lib.clips.split:run_split_stage", ("split",), ("dataset",),
                  description="scene-level encoder / finetune / kb / val / test subsets with a leak check"),
        StageSpec("clips", "kept_lib.clips.extract:run_clips_stage", ("clips",), ("dataset", "split"),
                  description="7-frame clips, ego trajectories and status, eval agents, VQA rows (Parquet)"),
        StageSpec("encoder", "kept_lib.video_encoder.train:run_encoder_stage", ("encoder",), ("dataset", "clips"),
                  description="TFSF video encoder, self-supervised with hard negatives"),
        StageSpec("kb", "kept_lib.kb.stage:run_kb_stage", ("kb",), ("dataset", "clips", "encoder"),
                  description="clip embeddings and the k-means + per-cluster HNSW knowledge base"),
        StageSpec("retrieve", "kept_lib.kb.stage:run_retrieve_stage", ("retrieve",), ("kb", "clips"),
                  description="top-K neighbours (other scenes only) for every finetune / val / test clip"),
        StageSpec("backbone", "kept_lib.vlm.stage:run_backbone_stage", ("vlm",),
                  description="the Qwen2-VL backbone: tiny (built here) or local weights"),
        StageSpec("stage_a", "kept_lib.finetune.stages:run_stage_a", ("vlm", "stage_a"), ("backbone", "dataset", "clips"),
                  enabled=lambda cfg: cfg.stage_a.enabled,
                  description="LoRA stage A: spatial VQA (class, size, distance)"),
        StageSpec("stage_b", "kept_lib.finetune.stages:run_stage_b", ("vlm", "stage_b"),
                  lambda cfg: (_model_before_stage_b(cfg), "dataset", "clips"),
                  enabled=lambda cfg: cfg.stage_b.enabled,
                  description="LoRA stage B: surround-view trajectory prediction"),
        StageSpec("stage_c", "kept_lib.finetune.stages:run_stage_c", ("vlm", "stage_c"),
                  lambda cfg: (_model_before_stage_c(cfg), "dataset", "clips", "retrieve"),
                  description="LoRA stage C: 7 front frames with retrieved exemplars"),
        StageSpec("predict", "kept_lib.vlm.stage:run_predict_stage", ("vlm", "predict"),
                  ("stage_c", "dataset", "clips", "retrieve"),
                  description="RAG generation on the evaluation subset, parsed to trajectories"),
        StageSpec("baselines", "kept_lib.evaluation.baselines:run_baselines_stage", ("baselines",), ("clips", "retrieve"),
                  description="stay-still, constant velocity (+yaw rate), ego MLP, retrieval-only"),
        StageSpec("evaluate", "kept_lib.evaluation.stage:run_evaluate_stage", ("evaluate",),
                  ("predict", "baselines", "clips", "dataset"),
                  description="L2 / collision tables (NoAvg and TemAvg) and the HTML report"),
    )
)

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "default.yaml"

KEPT = PipelineDefinition(
    name="kept",
    graph=STAGES,
    config_model=PipelineConfig,
    default_config=str(DEFAULT_CONFIG) if DEFAULT_CONFIG.is_file() else None,
)

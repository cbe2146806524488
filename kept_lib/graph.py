"""The KEPT pipeline: its DAG, top to bottom (docs/contracts.md has the files each stage writes).

``kept_dag`` is the only place a stage's parents are written. Parents that depend on the config
implement the paper's Table 3 ablations: with Stage A off, Stage B starts from the backbone; with Stage B
off, Stage C starts from Stage A (or the backbone); only the affected artifacts' keys change.
"""

from __future__ import annotations

from pathlib import Path

from kept_lib.clips.extract import run_clips_stage as _clips
from kept_lib.clips.split import run_split_stage as _split
from kept_lib.config import PipelineConfig
from kept_lib.dataset.stage import run_dataset_stage as _dataset
from kept_lib.evaluation.baselines import run_baselines_stage as _baselines
from kept_lib.evaluation.stage import run_evaluate_stage as _evaluate
from kept_lib.finetune.stages import run_stage_a as _stage_a
from kept_lib.finetune.stages import run_stage_b as _stage_b
from kept_lib.finetune.stages import run_stage_c as _stage_c
from kept_lib.kb.stage import run_kb_stage as _kb
from kept_lib.kb.stage import run_retrieve_stage as _retrieve
from kept_lib.pipeline import PipelineDefinition, stage
from kept_lib.video_encoder.train import run_encoder_stage as _encoder
from kept_lib.vlm.backbone import run_backbone_stage as _backbone
from kept_lib.vlm.predict import run_predict_stage as _predict

run_dataset_stage = stage("dataset", sections=("dataset",), description="synthetic nuScenes-format world, or a checked nuScenes dataroot")(_dataset)
run_split_stage = stage("split", sections=("split",), description="scene-level encoder / finetune / kb / val / test subsets with a leak check")(_split)
run_clips_stage = stage("clips", sections=("clips",), description="7-frame clips, ego trajectories and status, eval agents, VQA rows (Parquet)")(_clips)
run_encoder_stage = stage("encoder", sections=("encoder",), description="TFSF video encoder, self-supervised with hard negatives")(_encoder)
run_kb_stage = stage("kb", sections=("kb",), description="clip embeddings and the k-means + per-cluster HNSW knowledge base")(_kb)
run_retrieve_stage = stage("retrieve", sections=("retrieve",), description="top-K neighbours (other scenes only) for every finetune / val / test clip")(_retrieve)
run_backbone_stage = stage("backbone", sections=("vlm",), description="the Qwen2-VL backbone: tiny (built here) or local weights")(_backbone)
run_stage_a = stage("stage_a", sections=("vlm", "stage_a"), enabled=lambda cfg: cfg.stage_a.enabled, description="LoRA stage A: spatial VQA (class, size, distance)")(_stage_a)
run_stage_b = stage("stage_b", sections=("vlm", "stage_b"), enabled=lambda cfg: cfg.stage_b.enabled, description="LoRA stage B: surround-view trajectory prediction")(_stage_b)
run_stage_c = stage("stage_c", sections=("vlm", "stage_c"), description="LoRA stage C: 7 front frames with retrieved exemplars")(_stage_c)
run_predict_stage = stage("predict", sections=("vlm", "predict"), description="RAG generation on the evaluation subset, parsed to trajectories")(_predict)
run_baselines_stage = stage("baselines", sections=("baselines",), description="stay-still, constant velocity (+yaw rate), ego MLP, retrieval-only")(_baselines)
run_evaluate_stage = stage("evaluate", sections=("evaluate",), description="L2 / collision tables (NoAvg and TemAvg) and the HTML report")(_evaluate)


def kept_dag(stage):
    """KEPT, top to bottom: each line is one stage and the parents it reads (DESIGN.md's DAG)."""
    dataset = stage(run_dataset_stage)
    split = stage(run_split_stage, dataset)
    clips = stage(run_clips_stage, dataset, split)
    encoder = stage(run_encoder_stage, dataset, clips)
    kb = stage(run_kb_stage, dataset, clips, encoder)
    retrieve = stage(run_retrieve_stage, kb, clips)
    backbone = stage(run_backbone_stage)
    stage_a = stage(run_stage_a, backbone, dataset, clips)
    stage_b = stage(run_stage_b, stage_a or backbone, dataset, clips)
    stage_c = stage(run_stage_c, stage_b or stage_a or backbone, dataset, clips, retrieve)
    predict = stage(run_predict_stage, stage_c, dataset, clips, retrieve)
    baselines = stage(run_baselines_stage, clips, retrieve)
    stage(run_evaluate_stage, predict, baselines, clips, dataset)


DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "default.yaml"

KEPT = PipelineDefinition.from_dag(
    "kept", kept_dag, PipelineConfig, str(DEFAULT_CONFIG) if DEFAULT_CONFIG.is_file() else None
)

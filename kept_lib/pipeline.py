"""The KEPT pipeline: its DAG, top to bottom (docs/contracts.md has the files each stage writes).

``kept_dag`` is the only place a stage's parents are written. A parent passed positionally is the input
of its name (``run_kb_stage(ctx, dataset, clips, encoder)``); one passed by keyword plays the role the
keyword names: ``start``, the model a LoRA stage fine-tunes, and ``model``, the one predict runs. The
``start`` parents depend on the config and implement the paper's Table 3 ablations: with Stage A off,
Stage B starts from the backbone; with Stage B off, Stage C starts from Stage A (or the backbone); only the
affected artifacts' keys change. The tiny demo
backbone is first pretrained on a generated kinematics corpus (``pretrain``, off for real weights); "the
backbone" of the sentence above is then the pretrained one.
"""

from __future__ import annotations

from kept_lib.clips.stage import run_clips_stage, run_split_stage
from kept_lib.config import PipelineConfig
from kept_lib.dataset.stage import run_dataset_stage
from kept_lib.evaluation.stage import run_baselines_stage, run_evaluate_stage
from kept_lib.finetune.stage import run_pretrain, run_stage_a, run_stage_b, run_stage_c
from kept_lib.kb.stage import run_kb_stage, run_retrieve_stage
from kept_lib.engine.dag import PipelineDefinition
from kept_lib.video_encoder.stage import run_encoder_stage
from kept_lib.vlm.stage import run_backbone_stage, run_predict_stage


def kept_dag(stage):
    """KEPT, top to bottom: each line is one stage and the parents it reads (DESIGN.md's DAG)."""
    dataset = stage(run_dataset_stage)
    split = stage(run_split_stage, dataset)
    clips = stage(run_clips_stage, dataset, split)
    encoder = stage(run_encoder_stage, dataset, clips)
    kb = stage(run_kb_stage, dataset, clips, encoder)
    retrieve = stage(run_retrieve_stage, kb, clips)
    backbone = stage(run_backbone_stage)
    base = stage(run_pretrain, start=backbone) or backbone
    stage_a = stage(run_stage_a, dataset, clips, start=base)
    stage_b = stage(run_stage_b, dataset, clips, start=stage_a or base)
    stage_c = stage(run_stage_c, dataset, clips, retrieve, start=stage_b or stage_a or base)
    predict = stage(run_predict_stage, dataset, clips, retrieve, model=stage_c)
    baselines = stage(run_baselines_stage, clips, retrieve)
    stage(run_evaluate_stage, predict, baselines, clips, dataset)


# No default config file: with no --config, KEPT runs the embedded demo, PipelineConfig's defaults
# (kept_lib/config.py says where each value comes from; `kept config` prints them).
KEPT = PipelineDefinition.from_dag("kept", kept_dag, PipelineConfig)

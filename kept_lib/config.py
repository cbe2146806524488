"""The KEPT pipeline config: one typed section per stage, composed.

Each section's class lives next to the code it configures (``kept_lib/<package>/config.py``, and
``kept_lib/ablations.py`` for ``ablations``); this module only assembles them. ``kept config`` prints the
resolved result; ``configs/default.yaml`` is the embedded demo and ``configs/nuscenes.yaml`` an example for
real nuScenes and local Qwen2-VL weights.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator

from kept_lib.ablations import AblationsConfig
from kept_lib.clips.config import ClipsConfig, SplitConfig
from kept_lib.engine.config_loading import RunConfig, StoreConfig
from kept_lib.dataset.config import DatasetConfig
from kept_lib.evaluation.config import BaselinesConfig, EvaluateConfig
from kept_lib.finetune.config import PretrainConfig, StageAConfig, StageBConfig, StageCConfig, demo_stage_configs
from kept_lib.kb.config import KBConfig, RetrieveConfig
from kept_lib.video_encoder.config import EncoderTrainConfig
from kept_lib.vlm.config import PredictConfig, VLMConfig, demo_predict_config


class PipelineConfig(BaseModel):
    """Every section of the pipeline; a stage's key includes only the sections it declares."""

    model_config = ConfigDict(extra="forbid")

    store: StoreConfig = Field(default_factory=StoreConfig)  # artifact store location
    run: RunConfig = Field(default_factory=RunConfig)  # execution (progress, task runner)
    dataset: DatasetConfig = Field(default_factory=DatasetConfig)  # synthetic world or nuScenes dataroot
    split: SplitConfig = Field(default_factory=SplitConfig)  # scene-level subsets
    clips: ClipsConfig = Field(default_factory=ClipsConfig)  # 7-frame clips, trajectories, eval GT
    encoder: EncoderTrainConfig = Field(default_factory=EncoderTrainConfig)  # TFSF model + training
    kb: KBConfig = Field(default_factory=KBConfig)  # embeddings + k-means/HNSW index
    retrieve: RetrieveConfig = Field(default_factory=RetrieveConfig)  # top-K neighbours per clip
    vlm: VLMConfig = Field(default_factory=VLMConfig)  # backbone, image resolution, ego-status block
    # The LoRA stages default to the demo sizes (tiny random backbone, 2 CPU cores); the paper's values
    # (5 / 10 / 10 epochs, lr 1e-4, effective batch 8; no pretraining) are the classes' own defaults and
    # configs/nuscenes.yaml.
    pretrain: PretrainConfig = Field(default_factory=lambda: demo_stage_configs()["pretrain"])  # tiny backbone's kinematics prior
    stage_a: StageAConfig = Field(default_factory=lambda: demo_stage_configs()["stage_a"])  # spatial VQA LoRA
    stage_b: StageBConfig = Field(default_factory=lambda: demo_stage_configs()["stage_b"])  # surround-view LoRA
    stage_c: StageCConfig = Field(default_factory=lambda: demo_stage_configs()["stage_c"])  # front-view RAG LoRA
    # The demo decodes each number as the mean of the model's distribution (ours, named in every table); the
    # class default and configs/nuscenes.yaml keep the paper's most likely token.
    predict: PredictConfig = Field(default_factory=demo_predict_config)  # RAG generation on the eval subset
    baselines: BaselinesConfig = Field(default_factory=BaselinesConfig)  # non-VLM reference planners
    evaluate: EvaluateConfig = Field(default_factory=EvaluateConfig)  # metric protocols and report
    # What `kept ablate NAME` sweeps. No stage declares it, so it is in no artifact key: editing a list reruns nothing.
    ablations: AblationsConfig = Field(default_factory=AblationsConfig)  # variant lists of the Table 3-7 ablations

    @model_validator(mode="after")
    def _command_needs_navigation(self) -> PipelineConfig:
        # A protocol that reads the command would otherwise silently prompt "Navigation: none".
        if self.vlm.include_command and self.clips.navigation == "none":
            raise ValueError(
                f"vlm.input_protocol {self.vlm.input_protocol!r} reads the navigation command but "
                "clips.navigation is 'none'; set clips.navigation: command, or an input_protocol without "
                "the command (ego_no_command, no_command)"
            )
        return self

    @model_validator(mode="after")
    def _stage_c_is_the_planner(self) -> PipelineConfig:
        # Stage C trains the model that predict runs; the paper's stage ablation (Table 3) keeps it on
        if not self.stage_c.enabled:
            raise ValueError("stage_c.enabled=false: Stage C trains the planner that predict runs; the stage "
                             "ablation (paper Table 3) switches off stage_a / stage_b only")
        return self

    @model_validator(mode="after")
    def _random_head_trains(self) -> PipelineConfig:
        # Without `pretrain` the tiny backbone's tied head and embeddings are random until a stage trains them:
        # LoRA on the LM behind a frozen random head cannot make any token likely (demo_stage_configs).
        if self.vlm.model != "tiny" or self.pretrain.enabled:
            return self
        for name in ("stage_a", "stage_b", "stage_c"):  # the order a model passes through them
            stage = getattr(self, name)
            if not stage.enabled:
                continue
            if {stage.trainable.get(c, "frozen") for c in ("lm_head", "embed_tokens")} != {"frozen"}:
                return self  # this stage trains the head; the later ones start from it
            if stage.trainable.get("language_model") != "full":
                raise ValueError(
                    f"{name}.trainable: with pretrain.enabled=false the tiny backbone's output head is random and "
                    "a frozen random head cannot learn; set "
                    f"{name}.trainable={{vision_tower: frozen, merger: frozen, language_model: lora, lm_head: full}} "
                    "or keep pretrain on"
                )
        return self

"""The KEPT pipeline config: one typed section per stage, composed.

Each section's class lives next to the code it configures (``kept_lib/<package>/config.py``, and
``kept_lib/ablations.py`` for ``ablations``); this module only assembles them, one line per section.
``kept config`` prints the resolved result (nothing in the repository is a copy of it).

Where each value comes from (docs/configs.md):

- The embedded demo (a synthetic world, a tiny Qwen2-VL, 2 CPU cores) is what ``kept run`` runs with no
  ``--config``: every section's class defaults, except the five sections whose classes hold the paper's
  recipe (the LoRA stages, ``pretrain``, ``predict``); the demo's values of those are :data:`DEMO_SECTIONS`,
  below. These two are the only places the demo's values are written.
- The paper's settings for real nuScenes and Qwen2-VL weights are ``configs/nuscenes.yaml``.
- A config file replaces the sections it names field by field, on top of the class defaults: a file that
  names ``stage_a`` starts Stage A from the paper's recipe, not the demo's (configs/rehearsal.yaml does).
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from kept_lib.ablations import AblationsConfig
from kept_lib.clips.config import ClipsConfig, SplitConfig
from kept_lib.engine.run_config import RunConfig, StoreConfig
from kept_lib.dataset.config import DatasetConfig
from kept_lib.evaluation.config import BaselinesConfig, EvaluateConfig
from kept_lib.finetune.config import PretrainConfig, StageAConfig, StageBConfig, StageCConfig
from kept_lib.kb.config import KBConfig, RetrieveConfig
from kept_lib.video_encoder.config import EncoderTrainConfig
from kept_lib.vlm.config import PredictConfig, VLMConfig

# The demo's LoRA stages. The tiny backbone starts from random weights and ``pretrain`` gives it a number prior
# first, so the demo (a) uses a higher learning rate than the paper's 1e-4 (tuned for a pretrained 2B model)
# and a smaller effective batch (2: more, smaller steps), as one micro-batch of 2 rather than 2 accumulated
# micro-batches of 1: the same loss and step (the loss is normalised over the step's answer tokens either
# way), but matrix products large enough for both CPU cores (``vlm.backbone.cpu_threads_for``; Stage C 243 s
# -> 132 s on the 2-core VM), (b) trains LoRA adapters on the LM only, as the paper does, keeping the output
# head and embeddings ``pretrain`` trained (``lm_head: frozen``; tied in the tiny model): trained on 252 clips
# the head undoes the prior (every Stage C's val loss rose, 1.95 -> 2.16 for seed 0, while frozen it falls,
# 1.72 -> 1.37; docs/finetune.md, lever (n)). Without ``pretrain`` the head is random, and a frozen random
# head with std-0.02 weights behind a frozen final norm caps every logit near 2.5, so LoRA alone cannot make
# any token likely (toy answer loss 4.6 -> 4.1 with LoRA only, 4.6 -> 1.5 with the head trained):
# ``PipelineConfig`` then refuses a frozen head, (c) trains Stage C on the stride-1 ``finetune.parquet``
# clips (252 on the default 40-scene world) instead of the paper's non-overlapping ``finetune_sft.parquet``
# (36 there: too few for a small model to learn the contract), with the inference K = 2 exemplars, for 3
# epochs (with the head kept, its val loss stops falling after one or two; 3 beat 6 and 2 on val in 3 of 3
# seeds, docs/finetune.md lever (o)), and (d) caps samples / epochs so that A + B + C take about 1.5 minutes
# on two cores (docs/finetune.md has the measured times, loss curves and L2 against the untrained model and
# the baselines).
_DEMO_LORA: dict[str, Any] = dict(
    lr=3e-3, per_device_batch_size=2, grad_accum=1, checkpoint_every_steps=20, val_limit=16,
    trainable={"vision_tower": "frozen", "merger": "frozen", "language_model": "lora", "lm_head": "frozen"},
)

#: The embedded demo's values of the sections whose classes hold the paper's recipe: what ``PipelineConfig``
#: holds for such a section when no config file names it (a file that names it starts from the class).
DEMO_SECTIONS: dict[str, dict[str, Any]] = {
    # the tiny random backbone's kinematics prior (off in the class: real weights know numbers)
    "pretrain": dict(enabled=True, lr=3e-3, per_device_batch_size=8, grad_accum=1, warmup_ratio=0.05,
                     checkpoint_every_steps=100),
    "stage_a": dict(epochs=1.0, max_samples=320, **_DEMO_LORA),
    "stage_b": dict(epochs=2.0, max_samples=160, **_DEMO_LORA),
    "stage_c": dict(epochs=3.0, max_samples=256, top_k=2, clips_file="finetune.parquet", **_DEMO_LORA),
    # Each number is chosen as the token nearest the mean of the model's distribution over whole numbers (ours,
    # named in every table that quotes it: kept_lib.evaluation.provenance), not the paper's most likely token:
    # the tiny backbone's number tokens are coarse guesses one by one; on val, with Stages A-C as LoRA only, the
    # mean beat the most likely token in 3 of 3 seeds (3.26 vs 4.40 m L2 Avg; docs/finetune.md, lever (n)). Real
    # checkpoints spell numbers digit by digit; configs/nuscenes.yaml and configs/rehearsal.yaml name `predict`
    # and so keep the class default `token`, the paper's decoding.
    "predict": dict(number_choice="mean"),
}


#: The stages whose training batches ``run.loader_workers`` prepares in worker processes (docs/data-path.md).
LOADER_WORKER_STAGES = ("encoder", "pretrain", "stage_a", "stage_b", "stage_c")


def _demo(section: str, model: type[BaseModel]) -> Any:
    """The field default of a section with demo values: ``model`` built from ``DEMO_SECTIONS[section]``."""
    return Field(default_factory=lambda: model(**DEMO_SECTIONS[section]))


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
    # The LoRA stages and predict: the demo's values (DEMO_SECTIONS); their classes hold the paper's (5 / 10 / 10
    # epochs, lr 1e-4, effective batch 8, no pretraining, the most likely number token), as configs/nuscenes.yaml.
    pretrain: PretrainConfig = _demo("pretrain", PretrainConfig)  # tiny backbone's kinematics prior
    stage_a: StageAConfig = _demo("stage_a", StageAConfig)  # spatial VQA LoRA
    stage_b: StageBConfig = _demo("stage_b", StageBConfig)  # surround-view LoRA
    stage_c: StageCConfig = _demo("stage_c", StageCConfig)  # front-view RAG LoRA
    predict: PredictConfig = _demo("predict", PredictConfig)  # RAG generation on the eval subset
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
    def _loader_workers_name_stages_that_read_them(self) -> PipelineConfig:
        # run.loader_workers is read by the training loops only; another name would be silently ignored
        unread = sorted(set(self.run.loader_workers) - set(LOADER_WORKER_STAGES))
        if unread:
            raise ValueError(f"run.loader_workers names {unread}; only {list(LOADER_WORKER_STAGES)} have loader "
                             "workers (predict encodes in its own process: docs/data-path.md)")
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
        # LoRA on the LM behind a frozen random head cannot make any token likely (DEMO_SECTIONS).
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

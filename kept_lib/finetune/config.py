"""Typed configs of the three LoRA fine-tuning stages (paper §3.4, Table 3; reference notes §7).

One class per stage, sharing one field set (``LoRAStageConfig``). The stages differ only by data, epochs,
caps and the ``trainable`` map -- the freeze policy is data, applied by one function
(``kept_lib.finetune.lora.apply_trainable``). Defaults follow the paper / the reference LLaMA-Factory
yamls (rank 8, alpha 16, dropout 0, lr 1e-4, cosine, 10 % warmup, per-device batch 1 x grad-accum 8,
epochs 5 / 10 / 10, max_samples 100k / 20k / 10k): a config file that names a stage's section starts from
them. The embedded demo's sizes (tiny random backbone, 2 CPU cores) are ``kept_lib.config.DEMO_SECTIONS``,
the sections ``PipelineConfig`` uses when a config names none.

This module imports only pydantic, the standard library and the shared constrained types.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from kept_lib.engine.config_types import Fraction, NonNegativeFloat, NonNegativeInt, PositiveFloat, PositiveInt, Probability

#: Components of a Qwen2-VL / Qwen2.5-VL model that a ``trainable`` map can name.
COMPONENTS = ("vision_tower", "merger", "language_model", "embed_tokens", "lm_head")
#: What a component can be: untouched, LoRA adapters on its linear layers, or fully trained.
TrainMode = Literal["frozen", "lora", "full"]
#: The linear layers of a Qwen2 decoder layer (attention + MLP): LLaMA-Factory's ``lora_target: all``.
LLM_LINEAR_LAYERS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")


def _default_trainable() -> dict[str, str]:
    return {
        "vision_tower": "frozen",
        "merger": "frozen",
        "language_model": "lora",
        "embed_tokens": "frozen",
        "lm_head": "frozen",
    }


class LoRAStageConfig(BaseModel):
    """Fields shared by Stage A, B and C (each stage class only changes defaults)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = True  # ablation switch (Table 3): off -> the next stage starts from this stage's parent
    epochs: PositiveFloat = 5.0  # passes over the training set (paper: A 5, B 10, C 10); fractions allowed
    max_steps: NonNegativeInt = 0  # hard cap on optimizer steps (0 = no cap, epochs decide)
    lr: PositiveFloat = 1e-4  # peak AdamW learning rate (reference yamls: 1e-4)
    head_lr: PositiveFloat | None = None  # peak learning rate of a "full" lm_head / embed_tokens (tied: one tensor); None = lr
    weight_decay: float = 0.0  # AdamW weight decay (LLaMA-Factory / HF default 0)
    adam_betas: tuple[float, float] = (0.9, 0.999)  # AdamW betas
    warmup_ratio: Fraction = 0.1  # fraction of optimizer steps with linear warm-up
    scheduler: Literal["cosine", "linear", "constant"] = "cosine"  # LR decay after warm-up
    max_grad_norm: float = 1.0  # gradient clipping (HF Trainer default); 0 disables
    per_device_batch_size: PositiveInt = 1  # micro-batch per device (reference: 1)
    grad_accum: PositiveInt = 8  # micro-batches per optimizer step (effective batch = batch x accum = 8 on any number of ranks W: each rank accumulates accum / W, W must divide it)
    lora_rank: PositiveInt = 8  # LoRA rank r (LLaMA-Factory default 8)
    lora_alpha: float = 16.0  # LoRA alpha (LLaMA-Factory default 2 * rank)
    lora_dropout: Fraction = 0.0  # LoRA dropout (LLaMA-Factory default 0)
    target_modules: list[str] = Field(default_factory=lambda: list(LLM_LINEAR_LAYERS))  # leaf names of the linear layers that get LoRA, inside components marked "lora" (["all"] = every nn.Linear there)
    trainable: dict[str, TrainMode] = Field(default_factory=_default_trainable)  # freeze policy per component (COMPONENTS); unnamed components are frozen
    gradient_checkpointing: bool = False  # recompute activations in backward (saves memory on real backbones)
    checkpoint_every_steps: NonNegativeInt = 50  # save a resumable checkpoint every N optimizer steps (0 = only at the end)
    keep_checkpoints: PositiveInt = 2  # how many step checkpoints to keep on disk
    merge_previous: bool = True  # True: merge the parent's adapter and add a new one (paper's tooling); False: keep training the parent's adapter
    max_samples: NonNegativeInt = 100_000  # cap on training samples (reference max_samples), 0 = no cap
    val_limit: NonNegativeInt = 64  # cap on validation samples taken from the val subset (0 = no validation)
    eval_every_steps: NonNegativeInt = 0  # validation loss every N optimizer steps (0 = once per epoch and at the end)
    seed: int = 0  # seeds sample selection, templates, LoRA init and shuffling
    number_label_sigma: NonNegativeFloat = 0.0  # ours, not the paper's: > 0 trains each whole-number answer token on a Gaussian target over the vocabulary's number tokens by value, of this std in the contract's units (m, km/h; kept_lib.finetune.loss.NumberTargets); 0 = one-hot cross-entropy (the paper)
    supervise: Literal["last_answer", "every_answer"] = "last_answer"  # which assistant turns carry the loss: the last one (paper; LLaMA-Factory mask_history: true) or every one, the reference scenes' answers in the prompt too (mask_history: false)
    save_merged: bool = True  # also write model/ (the merged model, same layout as backbone/model)

    @field_validator("target_modules")
    @classmethod
    def _targets_named(cls, v: list[str]) -> list[str]:
        if not v or any(not t or not t.replace("_", "").replace(".", "").isalnum() for t in v):
            raise ValueError(f"target_modules must be non-empty leaf module names (e.g. 'q_proj') or ['all'], got {v}")
        return v

    @field_validator("trainable")
    @classmethod
    def _trainable_components(cls, v: dict[str, str]) -> dict[str, str]:
        unknown = sorted(set(v) - set(COMPONENTS))
        if unknown:
            raise ValueError(f"trainable names unknown components {unknown}; known: {list(COMPONENTS)}")
        if not any(mode != "frozen" for mode in v.values()):
            raise ValueError("trainable freezes every component: nothing would train")
        return v

    @model_validator(mode="after")
    def _merge_needs_lora(self) -> LoRAStageConfig:
        if not self.merge_previous and "lora" not in self.trainable.values():
            raise ValueError("merge_previous=False (keep training one adapter) needs a component in 'lora' mode")
        if not self.merge_previous and "full" in self.trainable.values():
            raise ValueError(
                "merge_previous=False carries only the LoRA adapter to the next stage; a 'full' component in "
                "trainable would be lost -- use merge_previous=True"
            )
        return self

    @model_validator(mode="after")
    def _head_lr_needs_a_trained_head(self) -> LoRAStageConfig:
        if self.head_lr is not None and "full" not in (self.trainable.get("lm_head"), self.trainable.get("embed_tokens")):
            raise ValueError("head_lr sets the learning rate of a trained lm_head / embed_tokens, but neither is "
                             "'full' in trainable")
        return self

    @property
    def effective_batch_size(self) -> int:
        """Samples per optimizer step: the same in one process and over ``W`` data-parallel ranks (each rank
        accumulates ``grad_accum / W`` micro-batches; ``kept_lib.finetune.batch_plan.grad_accum_per_rank``)."""
        return self.per_device_batch_size * self.grad_accum


class StageAConfig(LoRAStageConfig):
    """Stage A: spatial-perception VQA on the CAM_FRONT t0 image (classification, size, distance)."""

    epochs: PositiveFloat = 5.0  # reference step1.yaml: 5
    max_samples: NonNegativeInt = 100_000  # reference step1.yaml max_samples (the paper: "over 100,000" QA pairs)
    tasks: list[Literal["classify", "size", "distance"]] = Field(default_factory=lambda: ["classify", "size", "distance"])  # VQA tasks to generate
    questions_per_object: PositiveInt = 3  # QA pairs drawn per visible object (one per task, templates drawn by seed)
    min_visibility: int = Field(2, ge=0, le=4)  # keep objects whose nuScenes visibility level (1..4) is at least this (0 = every object)
    max_distance_m: float = 80.0  # skip objects farther than this (metres)

    @field_validator("tasks")
    @classmethod
    def _tasks_non_empty(cls, v: list[str]) -> list[str]:
        if not v or len(set(v)) != len(v):
            raise ValueError(f"tasks must be a non-empty list without repeats, got {v}")
        return v


class StageBConfig(LoRAStageConfig):
    """Stage B: surround-view (6 cameras at t0) + ego status + past 3 s + waypoint -> the 6-point future."""

    epochs: PositiveFloat = 10.0  # reference step2.yaml: 10
    max_samples: NonNegativeInt = 20_000  # reference step2.yaml max_samples
    clips_file: str = "finetune.parquet"  # clips file of the training set (stride-1 finetune clips)


class StageCConfig(LoRAStageConfig):
    """Stage C: 7 front frames + past states + navigation (+ ego status) -> the future, with RAG exemplars."""

    epochs: PositiveFloat = 10.0  # reference step3.yaml: 10
    max_samples: NonNegativeInt = 10_000  # reference step3.yaml max_samples
    top_k: int = Field(2, ge=0, le=8)  # retrieved exemplar scenes in each training prompt, as at inference (0 = none)
    clips_file: str = "finetune_sft.parquet"  # clips file of the training set (non-overlapping clips)


class PretrainConfig(LoRAStageConfig):
    """Stage ``pretrain``: the tiny backbone's number prior, from a generated kinematics corpus (issue 17).

    The corpus (``kept_lib.finetune.kinematics``) is drawn from a seeded motion model, never from the
    dataset: Stage C's prompt with content-free noise frames in its frame slots (``top_k`` references near
    the target's motion, then the target), answered with the target's future. A real backbone arrives knowing numbers, so the class
    default is off (the paper presets keep it off) and the pipeline runs it only for ``vlm.model: tiny``; the
    embedded demo turns it on (``kept_lib.config.DEMO_SECTIONS``) with every weight of the tiny LM trained (LoRA on a
    random base adapts nothing).
    """

    enabled: bool = False  # off for real weights; the demo's tiny random backbone turns it on
    epochs: PositiveFloat = 1.0  # passes over the generated corpus (a fresh corpus is cheaper than a second pass)
    top_k: int = Field(2, ge=0, le=8)  # references per prompt, as Stage C and predict use them
    reference_spread: NonNegativeFloat = 1.0  # how far the references' motions lie from the target's (1 = the default scales)
    change_probability: Probability = 0.5  # chance that acceleration / yaw rate change at t0
    stopped_fraction: Probability = 0.2  # share of (nearly) stopped cars, U(0, 1) m/s at t0
    max_speed: PositiveFloat = 14.0  # top of the uniform t0 speed range (m/s)
    command_threshold_m: PositiveFloat = 2.0  # lateral end offset of a turn command (clips.command_threshold_m)
    noise_frames: PositiveInt = 16  # distinct content-free frames drawn into the 7 frame slots of every scene
    max_samples: PositiveInt = 4000  # generated training samples (the corpus size; 0 is refused)
    val_limit: NonNegativeInt = 32  # generated validation samples (another seed stream; 0 = no validation)
    trainable: dict[str, TrainMode] = Field(
        default_factory=lambda: {"vision_tower": "frozen", "merger": "frozen", "language_model": "full", "lm_head": "full"}
    )  # every LM weight (and the tied head / embeddings) trains: the base is random

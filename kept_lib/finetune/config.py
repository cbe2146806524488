"""Typed configs of the three LoRA fine-tuning stages (paper §3.4, Table 3; reference notes §7).

One class per stage, sharing one field set (``LoRAStageConfig``). The stages differ only by data, epochs,
caps and the ``trainable`` map -- the freeze policy is data, applied by one function
(``kept_lib.finetune.lora.apply_trainable``). Defaults follow the paper / the reference LLaMA-Factory
yamls (rank 8, alpha 16, dropout 0, lr 1e-4, cosine, 10 % warmup, per-device batch 1 x grad-accum 8,
epochs 5 / 10 / 10, max_samples 100k / 20k / 10k). ``demo_stage_configs()`` gives the sizes that fit the
embedded synthetic demo on a laptop CPU.

This module imports only pydantic and the standard library.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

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
    epochs: float = 5.0  # passes over the training set (paper: A 5, B 10, C 10); fractions allowed
    max_steps: int = 0  # hard cap on optimizer steps (0 = no cap, epochs decide)
    lr: float = Field(1e-4, gt=0)  # peak AdamW learning rate (reference yamls: 1e-4)
    head_lr: float | None = Field(None, gt=0)  # peak learning rate of a "full" lm_head / embed_tokens (tied: one tensor); None = lr
    weight_decay: float = 0.0  # AdamW weight decay (LLaMA-Factory / HF default 0)
    adam_betas: tuple[float, float] = (0.9, 0.999)  # AdamW betas
    warmup_ratio: float = Field(0.1, ge=0, lt=1)  # fraction of optimizer steps with linear warm-up
    scheduler: Literal["cosine", "linear", "constant"] = "cosine"  # LR decay after warm-up
    max_grad_norm: float = 1.0  # gradient clipping (HF Trainer default); 0 disables
    per_device_batch_size: int = Field(1, ge=1)  # micro-batch per device (reference: 1)
    grad_accum: int = Field(8, ge=1)  # micro-batches per optimizer step (effective batch = batch x accum = 8 on any number of ranks W: each rank accumulates accum / W, W must divide it)
    lora_rank: int = Field(8, ge=1)  # LoRA rank r (LLaMA-Factory default 8)
    lora_alpha: float = 16.0  # LoRA alpha (LLaMA-Factory default 2 * rank)
    lora_dropout: float = Field(0.0, ge=0, lt=1)  # LoRA dropout (LLaMA-Factory default 0)
    target_modules: list[str] = Field(default_factory=lambda: list(LLM_LINEAR_LAYERS))  # leaf names of the linear layers that get LoRA, inside components marked "lora" (["all"] = every nn.Linear there)
    trainable: dict[str, TrainMode] = Field(default_factory=_default_trainable)  # freeze policy per component (COMPONENTS); unnamed components are frozen
    gradient_checkpointing: bool = False  # recompute activations in backward (saves memory on real backbones)
    checkpoint_every_steps: int = 50  # save a resumable checkpoint every N optimizer steps (0 = only at the end)
    keep_checkpoints: int = 2  # how many step checkpoints to keep on disk
    merge_previous: bool = True  # True: merge the parent's adapter and add a new one (paper's tooling); False: keep training the parent's adapter
    max_samples: int = 100_000  # cap on training samples (reference max_samples), 0 = no cap
    val_limit: int = 64  # cap on validation samples taken from the val subset (0 = no validation)
    eval_every_steps: int = 0  # validation loss every N optimizer steps (0 = once per epoch and at the end)
    seed: int = 0  # seeds sample selection, templates, LoRA init and shuffling
    number_label_sigma: float = Field(0.0, ge=0)  # ours, not the paper's: > 0 trains each whole-number answer token on a Gaussian target over the vocabulary's number tokens by value, of this std in the contract's units (m, km/h; kept_lib.finetune.loss.NumberTargets); 0 = one-hot cross-entropy (the paper)
    supervise: Literal["last_answer", "every_answer"] = "last_answer"  # which assistant turns carry the loss: the last one (paper; LLaMA-Factory mask_history: true) or every one, the reference scenes' answers in the prompt too (mask_history: false)
    save_merged: bool = True  # also write model/ (the merged model, same layout as backbone/model)

    @field_validator("max_steps", "checkpoint_every_steps", "max_samples", "val_limit", "eval_every_steps")
    @classmethod
    def _non_negative(cls, v: int, info) -> int:
        if v < 0:
            raise ValueError(f"{info.field_name} must be >= 0 (0 = off / no cap), got {v}")
        return v

    @field_validator("keep_checkpoints")
    @classmethod
    def _keep_at_least_one(cls, v: int) -> int:
        if v < 1:
            raise ValueError(f"keep_checkpoints must be >= 1 (resume needs the last one), got {v}")
        return v

    # a hand-written validator, not Field(gt=0): the stage configs redefine the field (their own default), and
    # a redefinition drops Field constraints while inherited validators still apply
    @field_validator("epochs")
    @classmethod
    def _epochs_positive(cls, v: float) -> float:
        if not v > 0:
            raise ValueError(f"epochs must be > 0, got {v}")
        return v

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

    epochs: float = 5.0  # reference step1.yaml: 5
    max_samples: int = 100_000  # reference step1.yaml max_samples (the paper: "over 100,000" QA pairs)
    tasks: list[Literal["classify", "size", "distance"]] = Field(default_factory=lambda: ["classify", "size", "distance"])  # VQA tasks to generate
    questions_per_object: int = Field(3, ge=1)  # QA pairs drawn per visible object (one per task, templates drawn by seed)
    min_visibility: int = 2  # keep objects whose nuScenes visibility level (1..4) is at least this
    max_distance_m: float = 80.0  # skip objects farther than this (metres)

    @field_validator("tasks")
    @classmethod
    def _tasks_non_empty(cls, v: list[str]) -> list[str]:
        if not v or len(set(v)) != len(v):
            raise ValueError(f"tasks must be a non-empty list without repeats, got {v}")
        return v

    @field_validator("min_visibility")
    @classmethod
    def _visibility_level(cls, v: int) -> int:
        if not 0 <= v <= 4:
            raise ValueError(f"min_visibility must be a nuScenes visibility level 0..4, got {v}")
        return v


class StageBConfig(LoRAStageConfig):
    """Stage B: surround-view (6 cameras at t0) + ego status + past 3 s + waypoint -> the 6-point future."""

    epochs: float = 10.0  # reference step2.yaml: 10
    max_samples: int = 20_000  # reference step2.yaml max_samples
    clips_file: str = "finetune.parquet"  # clips file of the training set (stride-1 finetune clips)


class StageCConfig(LoRAStageConfig):
    """Stage C: 7 front frames + past states + navigation (+ ego status) -> the future, with RAG exemplars."""

    epochs: float = 10.0  # reference step3.yaml: 10
    max_samples: int = 10_000  # reference step3.yaml max_samples
    top_k: int = 2  # retrieved exemplar scenes in each training prompt, as at inference (0 = none)
    clips_file: str = "finetune_sft.parquet"  # clips file of the training set (non-overlapping clips)

    @field_validator("top_k")
    @classmethod
    def _top_k_range(cls, v: int) -> int:
        if not 0 <= v <= 8:
            raise ValueError(f"top_k must be in 0..8 (0 = no exemplars), got {v}")
        return v


class PretrainConfig(LoRAStageConfig):
    """Stage ``pretrain``: the tiny backbone's number prior, from a generated kinematics corpus (issue 17).

    The corpus (``kept_lib.finetune.kinematics``) is drawn from a seeded motion model, never from the
    dataset: Stage C's prompt with content-free noise frames in its frame slots (``top_k`` references near
    the target's motion, then the target), answered with the target's future. A real backbone arrives knowing numbers, so the class
    default is off (the paper presets keep it off) and the pipeline runs it only for ``vlm.model: tiny``; the
    embedded demo turns it on (``demo_stage_configs``) with every weight of the tiny LM trained (LoRA on a
    random base adapts nothing).
    """

    enabled: bool = False  # off for real weights; the demo's tiny random backbone turns it on
    epochs: float = 1.0  # passes over the generated corpus (a fresh corpus is cheaper than a second pass)
    top_k: int = Field(2, ge=0, le=8)  # references per prompt, as Stage C and predict use them
    reference_spread: float = Field(1.0, ge=0)  # how far the references' motions lie from the target's (1 = the default scales)
    change_probability: float = Field(0.5, ge=0, le=1)  # chance that acceleration / yaw rate change at t0
    stopped_fraction: float = Field(0.2, ge=0, le=1)  # share of (nearly) stopped cars, U(0, 1) m/s at t0
    max_speed: float = Field(14.0, gt=0)  # top of the uniform t0 speed range (m/s)
    command_threshold_m: float = Field(2.0, gt=0)  # lateral end offset of a turn command (clips.command_threshold_m)
    noise_frames: int = Field(16, ge=1)  # distinct content-free frames drawn into the 7 frame slots of every scene
    max_samples: int = 4000  # generated training samples (the corpus size; 0 is refused)
    val_limit: int = 32  # generated validation samples (another seed stream; 0 = no validation)
    trainable: dict[str, TrainMode] = Field(
        default_factory=lambda: {"vision_tower": "frozen", "merger": "frozen", "language_model": "full", "lm_head": "full"}
    )  # every LM weight (and the tied head / embeddings) trains: the base is random

    @field_validator("max_samples")
    @classmethod
    def _corpus_not_empty(cls, v: int) -> int:
        if v < 1:
            raise ValueError(f"max_samples is the generated corpus size and must be >= 1, got {v}")
        return v


def demo_stage_configs() -> dict[str, LoRAStageConfig]:
    """Stage configs sized for the embedded synthetic world and the tiny backbone on a 2-core CPU.

    The tiny backbone starts from random weights and ``pretrain`` gives it a number prior first, so the demo
    (a) uses a higher learning rate than the paper's 1e-4 (tuned for a pretrained 2B model) and a smaller
    effective batch (2: more, smaller steps), as one micro-batch of 2 rather than 2 accumulated micro-batches
    of 1: the same loss and step (the loss is normalised over the step's answer tokens either way), but matrix
    products large enough for both CPU cores (``vlm.backbone.cpu_threads_for``; Stage C 243 s -> 132 s on the
    2-core VM), (b) trains LoRA adapters on the LM only, as the paper does, keeping the output head and
    embeddings ``pretrain`` trained (``lm_head: frozen``; tied in the tiny model): trained on 252 clips the
    head undoes the prior (every Stage C's val loss rose, 1.95 -> 2.16 for seed 0, while frozen it falls,
    1.72 -> 1.37; docs/finetune.md, lever (n)). Without ``pretrain`` the head is random, and a frozen random
    head with std-0.02 weights behind a frozen final norm caps every logit near 2.5, so LoRA alone cannot make
    any token likely (toy answer loss 4.6 -> 4.1 with LoRA only, 4.6 -> 1.5 with the head trained):
    ``PipelineConfig`` then refuses a frozen head, (c) trains Stage C on the stride-1
    ``finetune.parquet`` clips (252 on the default 40-scene world) instead of the paper's non-overlapping
    ``finetune_sft.parquet`` (36 there: too few for a small model to learn the contract), with the inference
    K = 2 exemplars, for 3 epochs (with the head kept, its val loss stops falling after one or two; 3 beat
    6 and 2 on val in 3 of 3 seeds, docs/finetune.md lever (o)), and
    (d) caps samples / epochs so that A + B + C take about 1.5 minutes on two cores (docs/finetune.md has the
    measured times, loss curves and L2 against the untrained model and the baselines).
    """
    trainable = {"vision_tower": "frozen", "merger": "frozen", "language_model": "lora", "lm_head": "frozen"}
    common = dict(lr=3e-3, per_device_batch_size=2, grad_accum=1, checkpoint_every_steps=20, val_limit=16,
                  trainable=trainable)
    return {
        "pretrain": PretrainConfig(enabled=True, lr=3e-3, per_device_batch_size=8, grad_accum=1, warmup_ratio=0.05,
                                   checkpoint_every_steps=100),
        "stage_a": StageAConfig(epochs=1.0, max_samples=320, **common),
        "stage_b": StageBConfig(epochs=2.0, max_samples=160, **common),
        "stage_c": StageCConfig(epochs=3.0, max_samples=256, top_k=2, clips_file="finetune.parquet", **common),
    }

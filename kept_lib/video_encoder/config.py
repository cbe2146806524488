"""Typed configs of the TFSF video encoder, its self-supervised training and clip embedding.

Defaults are the embedded demo (small images, a small Swin, ten epochs: the ``encoder`` stage takes about
2.8 minutes on two CPU cores, docs/encoder.md). The paper's values are in the comments and in the named presets
:func:`tfsf_model_config_paper` / :func:`encoder_train_config_paper` (paper §3.1-3.2).

This module imports only pydantic and the standard library.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from kept_lib.engine.config_types import NonNegativeInt

SWIN_PRESETS: dict[str, dict] = {
    # swin_tiny_patch4_window7_224 (Swin-T, 28 M params): the paper's spatial backbone.
    "tiny": {"embed_dim": 96, "depths": (2, 2, 6, 2), "num_heads": (3, 6, 12, 24), "window_size": 7},
    # embedded demo: 4 stages, 0.8 M params, runs on a laptop CPU at 64x64.
    "demo": {"embed_dim": 24, "depths": (1, 1, 2, 1), "num_heads": (1, 2, 4, 8), "window_size": 4},
    # unit tests: the smallest 4-stage Swin.
    "test": {"embed_dim": 8, "depths": (1, 1, 1, 1), "num_heads": (1, 1, 2, 2), "window_size": 2},
}


class SwinConfig(BaseModel):
    """Explicit dimensions of the timm Swin Transformer used as the spatial branch."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    embed_dim: int = Field(24, ge=1)  # channels of stage 1; stage l has embed_dim * 2**(l-1) (Swin-T: 96)
    depths: tuple[int, int, int, int] = (1, 1, 2, 1)  # blocks per stage, always four stages (Swin-T: 2, 2, 6, 2)
    num_heads: tuple[int, int, int, int] = (1, 2, 4, 8)  # attention heads per stage (Swin-T: 3, 6, 12, 24)
    window_size: int = Field(4, ge=1)  # attention window in tokens (Swin-T: 7)
    patch_size: int = Field(4, ge=1)  # Swin patch embedding stride (Swin-T: 4)
    drop_path_rate: float = 0.0  # stochastic depth (timm default for Swin-T: 0.1)

    @model_validator(mode="after")
    def _heads_divide_dims(self) -> SwinConfig:
        for i, heads in enumerate(self.num_heads):
            dim = self.embed_dim * 2**i
            if heads < 1 or dim % heads:
                raise ValueError(f"num_heads[{i}]={heads} must divide stage {i + 1} width {dim} (embed_dim * 2**{i})")
        if any(d < 1 for d in self.depths):
            raise ValueError(f"depths must all be >= 1 (all four Swin stages are used), got {self.depths}")
        if not 0.0 <= self.drop_path_rate < 1.0:
            raise ValueError(f"drop_path_rate must be in [0, 1), got {self.drop_path_rate}")
        return self

    @property
    def stage_channels(self) -> tuple[int, int, int, int]:
        """Channels of the four stage outputs."""
        return tuple(self.embed_dim * 2**i for i in range(4))  # type: ignore[return-value]


class TFSFModelConfig(BaseModel):
    """The TFSF encoder (paper §3.1) and its projection head (eq. 17)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    variant: Literal["full", "spatial_only", "frequency_only"] = "full"  # ablation of paper Table 7: which branches
    swin: Literal["tiny", "demo", "test"] | SwinConfig = "demo"  # preset name or explicit dims (paper: "tiny" = Swin-T)
    image_size: tuple[int, int] = (64, 64)  # (H, W) every frame is resized to; multiple of 32 (paper: 224, 224)
    patch_size: int = Field(8, ge=1)  # P, frequency-branch patch side in pixels; frames are padded to a multiple (paper: 16)
    freq_hidden: int = Field(256, ge=1)  # hidden width of the frequency MLP a (N_p) -> w_f (N_p)
    fused_channels: int = Field(32, ge=1)  # C', output channels of the 1x1 fusion conv = d (paper: 64)
    temporal_layers: int = Field(4, ge=1)  # L, transformer encoder layers over the frame sequence (paper: 4)
    temporal_heads: int = 4  # attention heads of the temporal transformer; must divide C' (paper: 8)
    temporal_mlp_ratio: float = 4.0  # feed-forward width = ratio * C' (paper: not stated; 4 as in ViT)
    temporal_dropout: float = 0.0  # dropout inside the temporal transformer (reference code: 0.1)
    frames: int = Field(7, ge=1)  # T, frames per clip; positional embeddings cover T + 1 tokens (paper: 7)
    head_hidden: int = Field(256, ge=1)  # width of the projection head's two hidden layers
    embed_dim: int = Field(128, ge=1)  # m, dimension of the L2-normalised embedding (paper: 128)
    fast_fusion: bool = True  # per-stage 1x1 conv at native resolution then upsample+sum (same math, less memory)
    pretrained_swin_path: str | None = None  # local .safetensors of timm Swin weights; never downloaded (paper: IN-1k)

    @field_validator("image_size", mode="before")
    @classmethod
    def _square(cls, v):
        return (v, v) if isinstance(v, int) else v

    @field_validator("image_size")
    @classmethod
    def _image_size(cls, v: tuple[int, int]) -> tuple[int, int]:
        if any(s < 32 or s % 32 for s in v):
            raise ValueError(f"image_size must be multiples of 32 (Swin patch 4 x three 2x merges), got {v}")
        return v

    @field_validator("pretrained_swin_path")
    @classmethod
    def _safetensors_only(cls, v: str | None) -> str | None:
        if v is not None and not v.endswith(".safetensors"):
            raise ValueError(f"pretrained_swin_path must be a local .safetensors file (no pickle), got {v!r}")
        return v

    @model_validator(mode="after")
    def _heads_divide(self) -> TFSFModelConfig:
        if self.fused_channels % self.temporal_heads:
            raise ValueError(
                f"temporal_heads={self.temporal_heads} must divide fused_channels={self.fused_channels}")
        if not 0.0 <= self.temporal_dropout < 1.0:
            raise ValueError(f"temporal_dropout must be in [0, 1), got {self.temporal_dropout}")
        return self

    @property
    def swin_config(self) -> SwinConfig:
        """The resolved Swin dimensions."""
        return self.swin if isinstance(self.swin, SwinConfig) else SwinConfig(**SWIN_PRESETS[self.swin])


class AugmentConfig(BaseModel):
    """Clip-consistent augmentation (paper eq. 16): parameters drawn once per view, applied to all frames."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    crop_scale: tuple[float, float] = (0.8, 1.0)  # RandomResizedCrop area fraction (paper/reference code: 0.8, 1.0)
    crop_ratio: tuple[float, float] = (0.75, 1.3333333)  # RandomResizedCrop aspect ratio range (torchvision default)
    hflip_p: float = Field(0.0, ge=0, le=1)  # probability of a horizontal flip of the view; mirrors left/right turns (reference: 0.5)
    jitter_p: float = Field(0.8, ge=0, le=1)  # probability that colour jitter is applied to the view
    brightness: float = Field(0.2, ge=0)  # ColorJitter brightness (reference code: 0.4; 0.4 collapses the demo embedding)
    contrast: float = Field(0.2, ge=0)  # ColorJitter contrast (reference code: 0.4)
    saturation: float = Field(0.2, ge=0)  # ColorJitter saturation (reference code: 0.4)
    hue: float = Field(0.05, ge=0, le=0.5)  # ColorJitter hue, in [0, 0.5] as torchvision's (reference code: 0.1)
    blur_p: float = Field(0.2, ge=0, le=1)  # probability of a Gaussian blur of the view (reference code: 0.5)
    blur_sigma: tuple[float, float] = (0.1, 1.5)  # Gaussian blur sigma range in output pixels
    load_scale: float = Field(1.5, ge=1)  # frames are decoded once at load_scale * image_size (>= 1: at least the model's resolution), then cropped (speed; 1.0 = exact)

    @field_validator("crop_scale", "crop_ratio", "blur_sigma")
    @classmethod
    def _range(cls, v: tuple[float, float], info) -> tuple[float, float]:
        if not 0.0 < v[0] <= v[1]:
            raise ValueError(f"{info.field_name} must be 0 < low <= high, got {v}")
        if info.field_name == "crop_scale" and v[1] > 1.0:
            raise ValueError(f"crop_scale high must be <= 1, got {v}")
        return v


class EncoderTrainConfig(BaseModel):
    """The ``encoder`` stage: self-supervised contrastive training (paper §3.2, Algorithm 1)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    model: TFSFModelConfig = Field(default_factory=TFSFModelConfig)  # the encoder to train
    augment: AugmentConfig = Field(default_factory=AugmentConfig)  # per-view augmentation
    epochs: int = Field(10, ge=1)  # E, passes over the encoder clips (paper: 50)
    batch_size: int = Field(8, ge=2)  # B, clips per mini-batch (paper: 8; >= 2: BatchNorm in the projection head, in-batch negatives)
    lr_encoder: float = Field(1e-4, gt=0)  # AdamW lr of the TFSF backbone theta, random-init Swin (paper: 1e-5, pretrained Swin)
    lr_head: float = Field(3e-4, gt=0)  # AdamW lr of the projection head phi (paper: 1e-4)
    lr_schedule: Literal["constant", "cosine"] = "cosine"  # lr after warm-up: flat or cosine to 0 (paper: none stated)
    warmup_epochs: float = Field(0.5, ge=0)  # linear lr warm-up over this many epochs (paper: none stated, i.e. 0)
    weight_decay: float = Field(1e-4, ge=0)  # AdamW weight decay of both groups (paper: 1e-4)
    temperature: float = Field(0.07, gt=0)  # tau of the InfoNCE loss (paper: 0.07)
    queue_size: int = Field(1024, ge=0)  # M_Q, FIFO memory queue of detached z^(2), starts empty (paper: 1024)
    hard_negatives: int = Field(10, ge=1)  # K, most similar negatives kept per anchor (paper: 10)
    negatives_include_positive: bool = True  # paper's in-batch set {z_j^k: j != i or k = 2} holds z_i^(2) itself
    exclude_same_scene_negatives: bool = True  # deviation: same-scene clips are never negatives (paper: False)
    negative_window: NonNegativeInt | None = None  # ...only those within this many keyframes of the anchor; None = whole scene
    batch_sampler: Literal["random", "scene_diverse"] = "scene_diverse"  # batch order (paper: "random")
    val_source: Literal["val_subset", "holdout"] = "val_subset"  # clips/val.parquet, or scene-wise holdout of encoder
    val_fraction: float = Field(0.1, gt=0, lt=1)  # share of encoder scenes held out when val_source == "holdout" (reference: 0.1)
    max_train_clips: int | None = Field(None, ge=2)  # cap on training clips (seeded subsample); None = all
    max_val_clips: int | None = Field(64, ge=2)  # cap on validation clips (seeded subsample); None = all
    select_by: Literal["val_loss", "val_retrieval"] = "val_loss"  # lowest validation loss or val_retrieval_ade
    retrieval_database: Literal["kb", "train"] = "kb"  # clips val_retrieval searches: clips/kb.parquet or train
    retrieval_k: int = Field(1, ge=1)  # val_retrieval: future L2 (ADE) of each val clip's k nearest database clips by embedding
    retrieval_max_clips: int | None = Field(1024, ge=2)  # cap on the database clips val_retrieval searches (seeded); None = all
    seed: int = 0  # seeds init, batch order, augmentation and subsampling
    torch_threads: int | None = Field(None, ge=1)  # torch intra-op threads while training; None = torch's default (all cores)


def tfsf_model_config_paper(**overrides) -> TFSFModelConfig:
    """The paper's encoder: Swin-T at 224x224, P=16, C'=64, 4 x 8-head temporal layers, 7 frames, m=128."""
    base = dict(variant="full", swin="tiny", image_size=(224, 224), patch_size=16, fused_channels=64,
                temporal_layers=4, temporal_heads=8, temporal_dropout=0.1, frames=7, embed_dim=128)
    return TFSFModelConfig(**{**base, **overrides})


def encoder_train_config_paper(**overrides) -> EncoderTrainConfig:
    """The paper's training recipe (§3.2): 50 epochs, B=8, lr 1e-5 / 1e-4, wd 1e-4, tau 0.07, M=1024, K=10.

    Literal negatives: no false-negative masking, random batches; constant learning rates (no schedule is
    stated); the lowest-validation-loss checkpoint (the demo defaults deviate, see the fields).
    """
    augment = AugmentConfig(crop_scale=(0.8, 1.0), hflip_p=0.5, brightness=0.4, contrast=0.4, saturation=0.4,
                            hue=0.1, blur_p=0.5)  # the reference code's strengths (the paper names no values)
    base = dict(model=tfsf_model_config_paper(), augment=augment, epochs=50,
                batch_size=8, lr_encoder=1e-5, lr_head=1e-4, weight_decay=1e-4, temperature=0.07, queue_size=1024,
                hard_negatives=10, exclude_same_scene_negatives=False, negative_window=None, batch_sampler="random",
                lr_schedule="constant", warmup_epochs=0.0, select_by="val_loss", max_val_clips=None)
    return EncoderTrainConfig(**{**base, **overrides})

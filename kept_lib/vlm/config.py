"""Typed configs of the VLM half of KEPT: the shared backbone section ``vlm`` and the ``predict`` stage.

``VLMConfig`` is one section shared by ``backbone``, ``stage_a/b/c`` and ``predict`` (it is in each of
their keys), so the image resolution, the prompt variant and the model source are one setting for
training and inference. Defaults are the embedded demo: a tiny Qwen2-VL built from a config, 56x56 images
(4 visual tokens each, so 7 + K*7 frames stay cheap on a laptop CPU). For real weights set
``model: /path/to/Qwen2-VL-2B-Instruct`` and e.g. ``image_width: 448, image_height: 252``.

This module imports only pydantic and the standard library.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

#: Pixel side of one visual token of Qwen2-VL / Qwen2.5-VL: patch 14 x spatial merge 2.
VISUAL_TOKEN_PX = 28
#: The smallest image area Qwen2-VL's processor keeps without upscaling (its default ``min_pixels``).
QWEN_MIN_PIXELS = 56 * 56


class VLMConfig(BaseModel):
    """The vision-language backbone, its input resolution and the prompt variant (section ``vlm``)."""

    model_config = ConfigDict(extra="forbid")

    model: str = "tiny"  # "tiny" (built from the tiny_* fields below) or a local Qwen2-VL / Qwen2.5-VL checkpoint directory; never downloaded
    image_width: int = 56  # every image (front frames, surround views) is resized to this width before the processor; training and inference share it
    image_height: int = 56  # ... and this height; both multiples of 28 (patch 14 x merge 2): (W/28)*(H/28) visual tokens per image
    include_ego_status: bool = True  # add the ego-status block (speed, forward/left acceleration, yaw rate) to every scene in the prompt (paper Table 7 "*")
    seed: int = 0  # seeds the tiny model's random weights and the tokenizer corpus; generation seed for sampling
    device: Literal["auto", "cpu", "cuda", "mps"] = "auto"  # auto: cuda, else mps, else cpu
    dtype: Literal["auto", "float32", "bfloat16", "float16"] = "auto"  # auto: bfloat16 on cuda, float32 elsewhere
    cpu_threads: int | None = Field(None, ge=1)  # torch intra-op threads on CPU; None: 1 for the tiny backbone (its ops are too small to gain from threads and OpenMP spin-waits cost ~10x on a busy machine), torch's default for real checkpoints
    # --- tiny backbone (used only when model == "tiny") ---
    tiny_hidden_size: int = Field(128, ge=1)  # language model width
    tiny_intermediate_size: int = Field(256, ge=1)  # language model MLP width
    tiny_num_layers: int = Field(2, ge=1)  # language model decoder layers
    tiny_num_heads: int = Field(4, ge=1)  # attention heads (head_dim = hidden / heads, must be even and divisible into the M-RoPE sections)
    tiny_num_kv_heads: int = Field(2, ge=1)  # key/value heads (grouped-query attention); divides tiny_num_heads
    tiny_vision_depth: int = Field(2, ge=1)  # vision transformer blocks
    tiny_vision_embed_dim: int = Field(64, ge=1)  # vision transformer width
    tiny_vision_num_heads: int = Field(2, ge=1)  # vision attention heads; divides tiny_vision_embed_dim
    tiny_vision_mlp_ratio: int = Field(2, ge=1)  # vision MLP width / embed dim
    tiny_patch_size: int = Field(14, ge=1)  # vision patch side in pixels (Qwen2-VL: 14)
    tiny_spatial_merge_size: int = Field(2, ge=1)  # patches merged per side into one visual token (Qwen2-VL: 2)
    tiny_vocab_size: int = 2048  # target size of the byte-level BPE vocabulary trained on the prompt corpus (the result may be smaller)
    tiny_max_position_embeddings: int = Field(8192, ge=1)  # longest sequence the tiny model is configured for

    @field_validator("model")
    @classmethod
    def _model_nonempty(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("model must be 'tiny' or a local checkpoint directory, got an empty string")
        return v

    @field_validator("image_width", "image_height")
    @classmethod
    def _image_side(cls, v: int) -> int:
        if v < 56 or v % VISUAL_TOKEN_PX:
            raise ValueError(
                f"image side must be a multiple of {VISUAL_TOKEN_PX} (patch 14 x merge 2) and >= 56 "
                f"(Qwen2-VL's processor upscales smaller images), got {v}"
            )
        return v

    @field_validator("tiny_vocab_size")
    @classmethod
    def _vocab(cls, v: int) -> int:
        if v < 300:
            raise ValueError(f"tiny_vocab_size must be >= 300 (256 byte symbols + special tokens + merges), got {v}")
        return v

    @model_validator(mode="after")
    def _check_dims(self) -> VLMConfig:
        if self.tiny_hidden_size % self.tiny_num_heads:
            raise ValueError(
                f"tiny_hidden_size ({self.tiny_hidden_size}) must be divisible by tiny_num_heads ({self.tiny_num_heads})"
            )
        head_dim = self.tiny_hidden_size // self.tiny_num_heads
        if head_dim % 4:
            raise ValueError(
                f"tiny head_dim = tiny_hidden_size / tiny_num_heads = {head_dim} must be a multiple of 4 "
                "(M-RoPE splits head_dim/2 into temporal/height/width sections)"
            )
        if self.tiny_num_heads % self.tiny_num_kv_heads:
            raise ValueError(
                f"tiny_num_heads ({self.tiny_num_heads}) must be divisible by tiny_num_kv_heads ({self.tiny_num_kv_heads})"
            )
        if self.tiny_vision_embed_dim % self.tiny_vision_num_heads:
            raise ValueError(
                f"tiny_vision_embed_dim ({self.tiny_vision_embed_dim}) must be divisible by "
                f"tiny_vision_num_heads ({self.tiny_vision_num_heads})"
            )
        if (self.tiny_vision_embed_dim // self.tiny_vision_num_heads) % 4:
            raise ValueError("tiny vision head_dim (embed_dim / heads) must be a multiple of 4 (2-D rotary embedding)")
        if self.model == "tiny":
            side = self.tiny_patch_size * self.tiny_spatial_merge_size
            for name in ("image_width", "image_height"):
                if getattr(self, name) % side:
                    raise ValueError(f"{name} must be a multiple of tiny_patch_size * tiny_spatial_merge_size = {side}")
        return self

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) in pixels, PIL order."""
        return (self.image_width, self.image_height)


class PredictConfig(BaseModel):
    """The ``predict`` stage: retrieval-augmented generation over one subset's clips."""

    model_config = ConfigDict(extra="forbid")

    subset: Literal["test", "val", "finetune"] = "test"  # which clips to predict; `test` is the official val split (held out)
    top_k: int = 2  # exemplars (retrieved reference scenes) per query, 0..5; 0 = no retrieval in the prompt
    batch_size: int = Field(16, ge=1)  # queries per generate() call (left padding)
    max_new_tokens: int = 96  # generation budget; with constraints on the decoder finishes the contract within it (error if it cannot)
    constrained: bool = True  # TrajectoryJSONLogitsProcessor: every generation is a valid contract instance
    do_sample: bool = False  # False = greedy decoding (the default, deterministic)
    temperature: float = Field(1.0, gt=0)  # sampling temperature (only with do_sample)
    top_p: float = Field(1.0, gt=0, le=1)  # nucleus sampling mass (only with do_sample)
    on_failure: Literal["fail", "constant_velocity"] = "constant_velocity"  # a failed parse stays a failure (pred null) or gets the constant-velocity fallback; both are counted
    limit: int | None = Field(None, ge=1)  # predict only the first N clips of the subset (None = all)
    kv_cache: Literal["dynamic", "static"] = "static"  # transformers KV cache: static preallocates prompt+max_new_tokens (no per-step concatenation; same tokens, tested)
    cache_exemplar_pixels: bool = True  # cache decoded images, processed pixel_values and vision-tower outputs of every frame across queries (False = the naive path, for benchmarks)

    @field_validator("top_k")
    @classmethod
    def _top_k(cls, v: int) -> int:
        if not 0 <= v <= 5:
            raise ValueError(f"top_k must be in 0..5 (paper Table 5 ablates 0-5), got {v}")
        return v

    @field_validator("max_new_tokens")
    @classmethod
    def _max_new(cls, v: int) -> int:
        if v < 16:
            raise ValueError(f"max_new_tokens must be >= 16 (the contract needs dozens of tokens), got {v}")
        return v


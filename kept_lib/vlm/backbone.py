"""The VLM backbone: device choice, the tiny Qwen2-VL, loading any local checkpoint, the ``backbone`` stage.

``vlm.model: tiny`` builds a ``Qwen2VLForConditionalGeneration`` from a small ``Qwen2VLConfig`` with
seeded random weights, a byte-level BPE tokenizer trained here on our prompt corpus (Qwen's pre-tokenizer,
special tokens and chat template) and a ``Qwen2VLProcessor``; all three are written with
``save_pretrained`` into ``model/`` so that every later stage loads it through the Auto classes exactly as
it loads real weights. ``vlm.model: /path/to/Qwen2-VL-2B-Instruct`` (or 7B, Qwen2.5-VL-3B/7B) is used in
place: the backbone artifact records the path and its parameter counts but does not copy the weights.
Nothing is ever fetched from a hub (``local_files_only=True``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from kept_lib.stage_api import ArtifactView, StageContext, StageInputError
from kept_lib.vlm.config import VLMConfig

#: Model types this package knows how to prompt (both use Qwen2VLProcessor-style inputs).
SUPPORTED_MODEL_TYPES = ("qwen2_vl", "qwen2_5_vl")
#: File in the backbone artifact naming where the weights are.
MODEL_SOURCE_FILE = "model_source.json"


def select_device(preference: str = "auto"):
    """Pick the device and compute dtype: cuda -> bfloat16, else mps -> float32, else cpu -> float32.

    Args:
        preference: "auto", "cpu", "cuda" or "mps"; an explicit choice that is not available raises.

    Returns:
        (torch.device, torch.dtype)
    """
    import torch

    if preference not in ("auto", "cpu", "cuda", "mps"):
        raise ValueError(f"device must be auto, cpu, cuda or mps, got {preference!r}")
    has_mps = getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()
    if preference == "cuda" or (preference == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise ValueError("device 'cuda' requested but torch.cuda.is_available() is False")
        return torch.device("cuda"), torch.bfloat16
    if preference == "mps" or (preference == "auto" and has_mps):
        if not has_mps:
            raise ValueError("device 'mps' requested but torch.backends.mps.is_available() is False")
        return torch.device("mps"), torch.float32
    return torch.device("cpu"), torch.float32


def resolve_dtype(name: str, device) -> Any:
    """``VLMConfig.dtype`` -> torch dtype ("auto": bfloat16 on cuda, float32 elsewhere)."""
    import torch

    if name == "auto":
        return torch.bfloat16 if torch.device(device).type == "cuda" else torch.float32
    return {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}[name]


def cpu_threads_for(cfg: VLMConfig) -> int | None:
    """Threads to use on CPU: ``cfg.cpu_threads``, else 1 for the tiny backbone, else None (torch default)."""
    if cfg.cpu_threads is not None:
        return cfg.cpu_threads
    return 1 if cfg.model == "tiny" else None


# ----------------------------------------------------------------------------------------------- tiny model


def _mrope_section(head_dim: int) -> list[int]:
    """Split head_dim/2 rotary frequencies into (temporal, height, width) like Qwen2-VL's [16, 24, 24] of 64."""
    half = head_dim // 2
    t = half // 4
    h = (half - t) // 2
    return [t, h, half - t - h]


def tiny_qwen2vl_config(cfg: VLMConfig, tokenizer):
    """The ``Qwen2VLConfig`` of the tiny backbone for ``tokenizer``'s vocabulary."""
    from transformers import Qwen2VLConfig

    ids = tokenizer.convert_tokens_to_ids
    head_dim = cfg.tiny_hidden_size // cfg.tiny_num_heads
    pad, eos = ids("<|endoftext|>"), ids("<|im_end|>")
    return Qwen2VLConfig(
        text_config=dict(
            vocab_size=len(tokenizer),
            hidden_size=cfg.tiny_hidden_size,
            intermediate_size=cfg.tiny_intermediate_size,
            num_hidden_layers=cfg.tiny_num_layers,
            num_attention_heads=cfg.tiny_num_heads,
            num_key_value_heads=cfg.tiny_num_kv_heads,
            max_position_embeddings=cfg.tiny_max_position_embeddings,
            rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "mrope_section": _mrope_section(head_dim)},
            bos_token_id=pad,
            eos_token_id=eos,
            pad_token_id=pad,
        ),
        vision_config=dict(
            depth=cfg.tiny_vision_depth,
            embed_dim=cfg.tiny_vision_embed_dim,
            hidden_size=cfg.tiny_hidden_size,  # the merger projects visual tokens to the LM width
            num_heads=cfg.tiny_vision_num_heads,
            mlp_ratio=cfg.tiny_vision_mlp_ratio,
            patch_size=cfg.tiny_patch_size,
            spatial_merge_size=cfg.tiny_spatial_merge_size,
            temporal_patch_size=2,
        ),
        image_token_id=ids("<|image_pad|>"),
        video_token_id=ids("<|video_pad|>"),
        vision_start_token_id=ids("<|vision_start|>"),
        vision_end_token_id=ids("<|vision_end|>"),
        tie_word_embeddings=True,
    )


def build_tiny_processor(cfg: VLMConfig, tokenizer):
    """A ``Qwen2VLProcessor`` whose image processor keeps ``cfg.image_size`` images as they are."""
    from transformers import Qwen2VLImageProcessor, Qwen2VLProcessor, Qwen2VLVideoProcessor

    side = cfg.tiny_patch_size * cfg.tiny_spatial_merge_size
    pixels = cfg.image_width * cfg.image_height
    common = dict(
        patch_size=cfg.tiny_patch_size,
        merge_size=cfg.tiny_spatial_merge_size,
        temporal_patch_size=2,
        min_pixels=min(side * side, pixels),
        max_pixels=max(pixels, 28 * 28 * 1280),
    )
    image_processor = Qwen2VLImageProcessor(**common)
    video_processor = Qwen2VLVideoProcessor(**common)
    return Qwen2VLProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=video_processor,
        chat_template=tokenizer.chat_template,
    )


def build_tiny_vlm(out_dir: Path, cfg: VLMConfig) -> Path:
    """Build the tiny Qwen2-VL (seeded random weights, local tokenizer, processor) and save it.

    Args:
        out_dir: folder to write the save_pretrained files into (created).
        cfg: the vlm section (tiny_* dims, image size, seed).

    Returns:
        ``out_dir``, loadable with ``load_vlm(out_dir)``.
    """
    import torch
    from transformers import Qwen2VLForConditionalGeneration

    from kept_lib.vlm.prompts import prompt_corpus
    from kept_lib.vlm.tokenizer import build_tiny_tokenizer

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tokenizer = build_tiny_tokenizer(prompt_corpus(cfg.seed), vocab_size=cfg.tiny_vocab_size)
    model_cfg = tiny_qwen2vl_config(cfg, tokenizer)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = Qwen2VLForConditionalGeneration(model_cfg)
    model.generation_config.eos_token_id = model_cfg.text_config.eos_token_id
    model.generation_config.pad_token_id = model_cfg.text_config.pad_token_id
    model.generation_config.bos_token_id = model_cfg.text_config.bos_token_id
    model.generation_config.do_sample = False
    model.save_pretrained(out_dir)
    build_tiny_processor(cfg, tokenizer).save_pretrained(out_dir)
    return out_dir


# ----------------------------------------------------------------------------------------------- loading


def read_model_type(path: Path) -> str:
    """``model_type`` of a local checkpoint's config.json.

    Raises:
        StageInputError: the folder or its config.json is missing or unreadable.
    """
    path = Path(path)
    if not path.is_dir():
        raise StageInputError(f"VLM checkpoint directory {path} does not exist (vlm.model must be 'tiny' or a local folder)")
    cfg_file = path / "config.json"
    if not cfg_file.is_file():
        raise StageInputError(f"VLM checkpoint directory {path} has no config.json")
    try:
        return str(json.loads(cfg_file.read_text(encoding="utf-8")).get("model_type", ""))
    except json.JSONDecodeError as e:
        raise StageInputError(f"{cfg_file} is not valid JSON: {e}") from None


def require_supported_model(path: Path) -> str:
    """``model_type`` of a local checkpoint, which must be one the pipeline can fine-tune and prompt.

    Raises:
        StageInputError: the folder or config.json is missing or unreadable, or the type is unsupported.
    """
    model_type = read_model_type(path)
    if model_type not in SUPPORTED_MODEL_TYPES:
        raise StageInputError(
            f"{Path(path)}/config.json has model_type {model_type!r}; supported: {list(SUPPORTED_MODEL_TYPES)}"
        )
    return model_type


def _model_class(model_type: str):
    if model_type == "qwen2_vl":
        from transformers import Qwen2VLForConditionalGeneration as cls
    elif model_type == "qwen2_5_vl":
        from transformers import Qwen2_5_VLForConditionalGeneration as cls
    else:
        from transformers import AutoModelForImageTextToText as cls
    return cls


def load_vlm(path: Path, device=None, dtype=None, for_training: bool = False):
    """Load a save_pretrained VLM folder (tiny artifact, merged fine-tuned model, or real checkpoint).

    Args:
        path: the folder (config.json, weights, tokenizer, processor files).
        device: torch device or string; None = ``select_device("auto")``.
        dtype: torch dtype; None = the device's default from ``select_device``.
        for_training: True -> ``model.train()`` and right padding; False -> ``eval()`` and left padding
            (batched generation).

    Returns:
        (model, processor)

    Raises:
        StageInputError: the folder or its config.json is missing, or transformers cannot load it.
    """
    from transformers import AutoProcessor

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    path = Path(path)
    model_type = read_model_type(path)
    if device is None or dtype is None:
        d, t = select_device("auto")
        device = d if device is None else device
        dtype = t if dtype is None else dtype
    try:
        processor = AutoProcessor.from_pretrained(str(path), local_files_only=True)
        model = _model_class(model_type).from_pretrained(str(path), local_files_only=True, dtype=dtype, use_safetensors=True)
    except (OSError, ValueError) as e:
        raise StageInputError(f"cannot load VLM from {path} (model_type {model_type!r}): {e}") from None
    model.to(device)
    model.train(for_training)
    processor.tokenizer.padding_side = "right" if for_training else "left"
    return model, processor


def resolve_model_source(cfg: VLMConfig, backbone_view: ArtifactView) -> Path:
    """Where the backbone's weights are: ``<artifact>/model`` for tiny, the checkpoint folder otherwise.

    Raises:
        StageInputError: the artifact does not match ``cfg.model``, or the folder is gone.
    """
    record = backbone_view.read_json(MODEL_SOURCE_FILE)
    if cfg.model == "tiny":
        if record.get("kind") != "tiny":
            raise StageInputError(
                f"vlm.model is 'tiny' but backbone artifact {backbone_view.key} was built from {record.get('path')!r}"
            )
        return backbone_view.file("model")
    path = Path(cfg.model).expanduser().resolve()
    if Path(record.get("path", "")) != path:
        raise StageInputError(
            f"vlm.model is {str(path)!r} but backbone artifact {backbone_view.key} records {record.get('path')!r}"
        )
    read_model_type(path)
    return path


def count_parameters_safetensors(path: Path) -> dict[str, int]:
    """Parameter counts from the safetensors headers of a checkpoint folder (no weights loaded)."""
    from safetensors import safe_open

    total = vision = 0
    files = sorted(Path(path).glob("*.safetensors"))
    if not files:
        raise StageInputError(f"VLM checkpoint directory {path} has no *.safetensors weights")
    for f in files:
        with safe_open(str(f), framework="pt") as sf:
            for name in sf.keys():
                n = 1
                for d in sf.get_slice(name).get_shape():
                    n *= int(d)
                total += n
                if "visual" in name:
                    vision += n
    return {"parameters": total, "vision_parameters": vision, "language_parameters": total - vision}


def run_backbone_stage(ctx: StageContext) -> dict[str, Any]:
    """Stage ``backbone``: build (tiny) or validate (local checkpoint) the VLM.

    Writes ``model/`` (tiny only: the save_pretrained folder) and ``model_source.json``
    ({"kind": "tiny"|"local", "path": "model" or the absolute checkpoint folder, "model_type"}).
    A local checkpoint is not copied (multi-GB): its config, processor and tokenizer are loaded and its
    parameters counted from the safetensors headers.

    Returns:
        summary: source, model_type, parameter counts, vocab size, hidden size, tokens per image.
    """
    from transformers import AutoConfig, AutoProcessor

    cfg = ctx.sections.get("vlm", ctx.config)
    if not isinstance(cfg, VLMConfig):
        raise StageInputError(f"stage {ctx.stage!r} needs the 'vlm' config section (VLMConfig), got {type(cfg).__name__}")
    if cfg.model == "tiny":
        model_dir = build_tiny_vlm(ctx.out_dir / "model", cfg)
        record = {"kind": "tiny", "path": "model"}
    else:
        model_dir = Path(cfg.model).expanduser().resolve()
        record = {"kind": "local", "path": str(model_dir)}
    model_type = require_supported_model(model_dir)
    record["model_type"] = model_type
    hf_cfg = AutoConfig.from_pretrained(str(model_dir), local_files_only=True)
    processor = AutoProcessor.from_pretrained(str(model_dir), local_files_only=True)
    counts = count_parameters_safetensors(model_dir)
    ctx.write_json(MODEL_SOURCE_FILE, record)
    text_cfg = getattr(hf_cfg, "text_config", hf_cfg)
    ip = processor.image_processor
    tokens_per_image = (cfg.image_width // (ip.patch_size * ip.merge_size)) * (cfg.image_height // (ip.patch_size * ip.merge_size))
    summary = {
        "source": record["kind"],
        "path": record["path"],
        "model_type": model_type,
        **counts,
        "vocab_size": len(processor.tokenizer),
        "model_vocab_size": int(text_cfg.vocab_size),
        "hidden_size": int(text_cfg.hidden_size),
        "num_layers": int(text_cfg.num_hidden_layers),
        "image_size": [cfg.image_width, cfg.image_height],
        "tokens_per_image": int(tokens_per_image),
    }
    ctx.log.info("backbone %s (%s): %d parameters", record["path"], model_type, counts["parameters"])
    return summary

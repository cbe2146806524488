"""The VLM backbone: device choice, checking and loading a local checkpoint (the tiny one or real weights).

``vlm.model: tiny`` is built by ``kept_lib.vlm.tiny_vlm`` into the backbone artifact's ``model/``, and
``vlm.model: smollm2-135m`` (or a ``*.gguf`` path) by ``kept_lib.vlm.graft`` (a pretrained LM grafted on a
Qwen2-VL);
``vlm.model: /path/to/Qwen2-VL-2B-Instruct`` (or 7B, Qwen2.5-VL-3B/7B) is used in place: the backbone
artifact records the path and its parameter counts but does not copy the weights. Both load through
``load_vlm`` with the Auto classes. Nothing is ever fetched from a hub (``local_files_only=True``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from kept_lib.engine.stage_api import ArtifactView, StageInputError
from kept_lib.vlm.config import VLMConfig, names_a_graft
from kept_lib.vlm.graft import check_gguf_lm, graft_gguf_path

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


def cpu_threads_for(cfg: VLMConfig, train_batch_size: int = 1) -> int | None:
    """Threads to use on CPU: ``cfg.cpu_threads``, else 1 for the tiny backbone, else None (torch default).

    Training the tiny backbone on micro-batches of several samples is the exception: its matrix products
    are large enough for threads, so it gets torch's default too (measured on 2 cores: ``pretrain``, 8 x
    ~755 tokens, 2.5x faster; Stage A / B / C, 2 x ~760 tokens, 1.7-1.8x faster than 2 micro-batches of 1
    on one thread).
    """
    if cfg.cpu_threads is not None:
        return cfg.cpu_threads
    return 1 if cfg.model == "tiny" and train_batch_size == 1 else None


# ----------------------------------------------------------------------------------------------- checkpoints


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

    A ``vlm.model`` that names a graft (``smollm2-135m``, a ``*.gguf`` path) is checked as the GGUF it
    reads and is the ``qwen2_vl`` the backbone stage will build from it.

    Raises:
        StageInputError: the folder or config.json is missing or unreadable, or the type is unsupported;
        for a graft, the GGUF file is missing, unreadable or not a Llama LM.
    """
    gguf_file = graft_gguf_path(str(path))
    if gguf_file is not None:
        check_gguf_lm(gguf_file)
        return "qwen2_vl"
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
    """Where the backbone's weights are: ``<artifact>/model`` for tiny and a graft, the checkpoint folder otherwise.

    Raises:
        StageInputError: the artifact does not match ``cfg.model``, or the folder is gone.
    """
    record = backbone_view.read_json(MODEL_SOURCE_FILE)
    if cfg.model == "tiny" or names_a_graft(cfg.model):
        kind = "tiny" if cfg.model == "tiny" else "graft"
        if record.get("kind") != kind:
            raise StageInputError(
                f"vlm.model is {cfg.model!r} but backbone artifact {backbone_view.key} is a {record.get('kind')!r} "
                f"backbone from {record.get('source', record.get('path'))!r}"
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


def checkpoint_summary(model_dir: Path, cfg: VLMConfig) -> dict[str, Any]:
    """What the backbone stage reports of a checkpoint folder, read without loading the weights.

    Returns:
        parameter counts (``count_parameters_safetensors``), vocab_size (the tokenizer's),
        model_vocab_size, hidden_size, num_layers, image_size [w, h] and tokens_per_image at ``cfg``'s size.
    """
    from transformers import AutoConfig, AutoProcessor

    hf_cfg = AutoConfig.from_pretrained(str(model_dir), local_files_only=True)
    processor = AutoProcessor.from_pretrained(str(model_dir), local_files_only=True)
    counts = count_parameters_safetensors(model_dir)
    text_cfg = getattr(hf_cfg, "text_config", hf_cfg)
    ip = processor.image_processor
    tokens_per_image = (cfg.image_width // (ip.patch_size * ip.merge_size)) * (cfg.image_height // (ip.patch_size * ip.merge_size))
    return {
        **counts,
        "vocab_size": len(processor.tokenizer),
        "model_vocab_size": int(text_cfg.vocab_size),
        "hidden_size": int(text_cfg.hidden_size),
        "num_layers": int(text_cfg.num_hidden_layers),
        "image_size": [cfg.image_width, cfg.image_height],
        "tokens_per_image": int(tokens_per_image),
    }

"""The tiny Qwen2-VL backbone: a small ``Qwen2VLConfig`` with seeded random weights, built and saved here.

``vlm.model: tiny`` builds a ``Qwen2VLForConditionalGeneration`` from a small ``Qwen2VLConfig`` with
seeded random weights, a byte-level BPE tokenizer trained here on our prompt corpus (Qwen's pre-tokenizer,
special tokens and chat template) and a ``Qwen2VLProcessor``; all three are written with
``save_pretrained`` into one folder so that every later stage loads it through the Auto classes
(``kept_lib.vlm.backbone.load_vlm``) exactly as it loads real weights.
"""

from __future__ import annotations

from pathlib import Path

from kept_lib.vlm.config import VLMConfig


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
    tokenizer = build_tiny_tokenizer(prompt_corpus(cfg.seed), vocab_size=cfg.tiny_vocab_size,
                                     pre_split=cfg.tiny_number_tokens)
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

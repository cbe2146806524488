"""The tiny Qwen2-VL backbone: a small ``Qwen2VLConfig`` with seeded random weights, built and saved here.

``vlm.model: tiny`` builds a ``Qwen2VLForConditionalGeneration`` from a small ``Qwen2VLConfig`` with
seeded random weights, a byte-level BPE tokenizer trained here on our prompt corpus (Qwen's pre-tokenizer,
special tokens and chat template) and a ``Qwen2VLProcessor``; all three are written with
``save_pretrained`` into one folder so that every later stage loads it through the Auto classes
(``kept_lib.vlm.backbone.load_vlm``) exactly as it loads real weights.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from kept_lib.vlm.config import VLMConfig

#: a token that is a number or a piece of one: ``-12.3``, ``12``, ``.3`` (a leading space allowed); not ``-``.
_NUMBER_TOKEN = re.compile(r" ?(-?(?:\d+(?:\.\d+)?|\.\d+))")


def tiny_vision_config(cfg: VLMConfig, lm_hidden_size: int) -> dict:
    """The small vision tower's Qwen2-VL ``vision_config`` (the ``tiny_vision_*`` fields); its merger projects
    visual tokens to the language model's width ``lm_hidden_size``. The tiny VLM and the graft share it."""
    return dict(
        depth=cfg.tiny_vision_depth,
        embed_dim=cfg.tiny_vision_embed_dim,
        hidden_size=lm_hidden_size,
        num_heads=cfg.tiny_vision_num_heads,
        mlp_ratio=cfg.tiny_vision_mlp_ratio,
        patch_size=cfg.tiny_patch_size,
        spatial_merge_size=cfg.tiny_spatial_merge_size,
        temporal_patch_size=2,
    )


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
        vision_config=tiny_vision_config(cfg, cfg.tiny_hidden_size),
        image_token_id=ids("<|image_pad|>"),
        video_token_id=ids("<|video_pad|>"),
        vision_start_token_id=ids("<|vision_start|>"),
        vision_end_token_id=ids("<|vision_end|>"),
        tie_word_embeddings=True,
    )


def number_value_features(tokens: Sequence[str | None], dims: int, scale: float,
                          periods: tuple[float, float] = (0.25, 400.0)) -> tuple[list[int], np.ndarray]:
    """Fourier features of the value of every number token, for the ``fourier`` number embedding.

    A random embedding makes ``12.3`` as far from ``12.4`` as from ``-40.0``; a real LM has learnt that
    close values are close. Here each number token's value v gets [sin(2 pi v / P_k), cos(2 pi v / P_k)]
    at ``dims // 2`` periods P_k spaced geometrically over ``periods`` (0.25 resolves one decimal, 400
    spans every value of the contract), so that with the LM head tied to the embeddings the logits over
    number tokens start as a smooth function of the value. A piece of a number (``-2`` of ``-2`` ``9.7``
    under the ``numbers`` split, ``.7`` under ``number_parts``) gets its own value.

    Args:
        tokens: the text of each token id (``kept_lib.vlm.tokenizer.token_strings``; None = not text).
        dims: how many embedding dimensions hold the features (even).
        scale: multiplies the features (sin/cos have std 1/sqrt(2) over values).

    Returns:
        (ids, features): the number tokens' ids (n,) and their features (n, dims), float32.
    """
    if dims % 2:
        raise ValueError(f"dims must be even, got {dims}")
    ids, values = [], []
    for i, text in enumerate(tokens):
        m = _NUMBER_TOKEN.fullmatch(text) if text is not None else None
        if m:
            ids.append(i)
            values.append(float(m.group(1)))
    period = np.geomspace(periods[0], periods[1], dims // 2)  # (dims/2,)
    angle = 2 * np.pi * np.asarray(values)[:, None] / period[None, :]  # (n, dims/2)
    features = scale * np.concatenate([np.sin(angle), np.cos(angle)], axis=1)  # (n, dims)
    return ids, features.astype(np.float32)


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
    from kept_lib.vlm.tokenizer import build_tiny_tokenizer, token_strings

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tokenizer = build_tiny_tokenizer(prompt_corpus(cfg.seed), vocab_size=cfg.tiny_vocab_size,
                                     pre_split=cfg.tiny_number_tokens)
    model_cfg = tiny_qwen2vl_config(cfg, tokenizer)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = Qwen2VLForConditionalGeneration(model_cfg)
    if cfg.tiny_number_embedding == "fourier":
        # the embedding is tied to the LM head: the value features shape both what a number reads as and
        # which numbers an output state makes likely; the other half of each row stays random (identity)
        embed = model.get_input_embeddings().weight  # (vocab, hidden)
        ids, features = number_value_features(token_strings(tokenizer), cfg.tiny_hidden_size // 2,
                                              scale=model_cfg.text_config.initializer_range * 2**0.5)
        with torch.no_grad():
            embed[ids, : features.shape[1]] = torch.from_numpy(features)
    model.generation_config.eos_token_id = model_cfg.text_config.eos_token_id
    model.generation_config.pad_token_id = model_cfg.text_config.pad_token_id
    model.generation_config.bos_token_id = model_cfg.text_config.bos_token_id
    model.generation_config.do_sample = False
    model.save_pretrained(out_dir)
    build_tiny_processor(cfg, tokenizer).save_pretrained(out_dir)
    return out_dir

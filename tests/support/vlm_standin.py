"""Stand-in checkpoints: random-weight folders with the file layout of Qwen2-VL-2B / Qwen2.5-VL-3B-Instruct.

No weights can be downloaded where KEPT is developed, yet the path a researcher takes first --
``vlm.model: /models/Qwen2-VL-2B-Instruct`` -- must be proven to load, train and decode. This module writes a
folder that a real checkpoint would be mistaken for by every loader KEPT uses:

- ``config.json`` in the published (transformers 4.4x, flat) format with the published values: widths, heads,
  the M-RoPE sections, the vision tower, the special-token ids, tied embeddings; ``generation_config.json``;
- ``preprocessor_config.json`` with the published ``min_pixels`` / ``max_pixels`` (3136 / 12845056),
  patch 14, merge 2, temporal patch 2 and CLIP normalisation;
- ``tokenizer.json`` + ``tokenizer_config.json`` + ``chat_template.json``: a byte-level BPE built here with
  the ``tokenizers`` library, Qwen2's pre-tokenizer (NFC, its split regex: digits one by one, then byte
  level), **151,643 regular tokens** (ids 0..151642) and the special tokens at their published ids
  (``<|endoftext|>`` 151643, ``<|im_start|>`` 151644, ``<|im_end|>`` 151645, ... ``<|vision_start|>`` 151652,
  ``<|image_pad|>`` 151655, ``<|video_pad|>`` 151656; Qwen2.5-VL adds the tool/FIM tokens up to 151664), and
  the Instruct chat template. The embedding matrix has the published 151,936 rows;
- ``model-0000i-of-0000n.safetensors`` + ``model.safetensors.index.json``: random weights in bfloat16 under
  the published tensor names (transformers 5 writes them back in that naming), sharded.

The regular vocabulary is the merges BPE learns on KEPT's own prompt corpus (so our prompts and answers split
into tokens like the real ones: digits alone, ``' seconds'``, ``'":'`` ...), extended by seeded filler merges
of letter strings up to the real size. Nothing of the published tokenizer, weights or files is copied: the
published *values* (dimensions, ids, pixel bounds) are written from the release's config files as looked up.

``layers=N`` keeps every width and the vocabulary but builds N decoder layers and N vision blocks (a small
model of the real layout, for tests and development); ``layers=None`` is the full published depth.

CLI: ``python -m tests.support.vlm_standin OUT_DIR [--preset qwen2-vl-2b-instruct|qwen2.5-vl-3b-instruct]
[--layers N] [--seed S]``.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

#: Regular (BPE) tokens of the Qwen2 vocabulary: ids 0 .. 151642.
QWEN2_REGULAR_TOKENS = 151_643
#: Rows of the published embedding / lm_head matrices (the vocabulary padded for efficient kernels).
QWEN2_EMBEDDING_ROWS = 151_936

#: Special tokens of Qwen2-VL-Instruct in id order from 151643 (published tokenizer_config.json).
QWEN2_VL_SPECIAL_TOKENS: tuple[str, ...] = (
    "<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>",
    "<|box_start|>", "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>", "<|vision_end|>",
    "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>",
)
#: Qwen2.5-VL adds the tool-call and fill-in-the-middle tokens (151657 .. 151664); the non-``<|...|>`` two are
#: not marked special in the release.
QWEN25_VL_EXTRA_TOKENS: tuple[str, ...] = (
    "<tool_call>", "</tool_call>", "<|fim_prefix|>", "<|fim_middle|>", "<|fim_suffix|>", "<|fim_pad|>",
    "<|repo_name|>", "<|file_sep|>",
)

_COMMON_IDS = {
    "bos_token_id": 151643, "eos_token_id": 151645, "vision_start_token_id": 151652, "vision_end_token_id": 151653,
    "vision_token_id": 151654, "image_token_id": 151655, "video_token_id": 151656,
}

#: Published config.json values (flat transformers-4.4x format), by preset. Sources: the releases'
#: config.json as reproduced in public code (see docs/gpu-plan.md, "Where the numbers come from").
PUBLISHED_CONFIGS: dict[str, dict[str, Any]] = {
    "qwen2-vl-2b-instruct": {
        "architectures": ["Qwen2VLForConditionalGeneration"], "attention_dropout": 0.0, **_COMMON_IDS,
        "hidden_act": "silu", "hidden_size": 1536, "initializer_range": 0.02, "intermediate_size": 8960,
        "max_position_embeddings": 32768, "max_window_layers": 28, "model_type": "qwen2_vl",
        "num_attention_heads": 12, "num_hidden_layers": 28, "num_key_value_heads": 2, "rms_norm_eps": 1e-06,
        "rope_theta": 1000000.0, "sliding_window": 32768, "tie_word_embeddings": True, "torch_dtype": "bfloat16",
        "transformers_version": "4.41.2", "use_cache": True, "use_sliding_window": False,
        "vision_config": {"depth": 32, "embed_dim": 1280, "mlp_ratio": 4, "num_heads": 16, "in_chans": 3,
                          "hidden_size": 1536, "patch_size": 14, "spatial_merge_size": 2, "spatial_patch_size": 14,
                          "temporal_patch_size": 2},
        "rope_scaling": {"type": "mrope", "mrope_section": [16, 24, 24]}, "vocab_size": QWEN2_EMBEDDING_ROWS,
    },
    "qwen2.5-vl-3b-instruct": {
        "architectures": ["Qwen2_5_VLForConditionalGeneration"], "attention_dropout": 0.0, **_COMMON_IDS,
        "hidden_act": "silu", "hidden_size": 2048, "initializer_range": 0.02, "intermediate_size": 11008,
        "max_position_embeddings": 128000, "max_window_layers": 70, "model_type": "qwen2_5_vl",
        "num_attention_heads": 16, "num_hidden_layers": 36, "num_key_value_heads": 2, "rms_norm_eps": 1e-06,
        "rope_theta": 1000000.0, "sliding_window": 32768, "tie_word_embeddings": True, "torch_dtype": "bfloat16",
        "transformers_version": "4.41.2", "use_cache": True, "use_sliding_window": False,
        "vision_config": {"depth": 32, "hidden_act": "silu", "hidden_size": 1280, "intermediate_size": 3420,
                          "num_heads": 16, "in_chans": 3, "out_hidden_size": 2048, "patch_size": 14,
                          "spatial_merge_size": 2, "spatial_patch_size": 14, "window_size": 112,
                          "fullatt_block_indexes": [7, 15, 23, 31], "tokens_per_second": 2, "temporal_patch_size": 2},
        "rope_scaling": {"type": "mrope", "mrope_section": [16, 24, 24]}, "vocab_size": QWEN2_EMBEDDING_ROWS,
    },
}

#: Published generation_config.json (greedy in effect: top_k 1); eos is <|im_end|> then <|endoftext|>.
PUBLISHED_GENERATION: dict[str, dict[str, Any]] = {
    "qwen2-vl-2b-instruct": {"bos_token_id": 151643, "pad_token_id": 151643, "do_sample": True,
                             "eos_token_id": [151645, 151643], "repetition_penalty": 1.0, "temperature": 0.01,
                             "top_p": 0.001, "top_k": 1},
    "qwen2.5-vl-3b-instruct": {"bos_token_id": 151643, "pad_token_id": 151643, "do_sample": True,
                               "eos_token_id": [151645, 151643], "repetition_penalty": 1.05, "temperature": 0.1,
                               "top_p": 0.001, "top_k": 1},
}

#: Published preprocessor_config.json values shared by both releases.
PUBLISHED_PREPROCESSOR: dict[str, Any] = {
    "min_pixels": 3136, "max_pixels": 12845056, "patch_size": 14, "temporal_patch_size": 2, "merge_size": 2,
    "image_mean": [0.48145466, 0.4578275, 0.40821073], "image_std": [0.26862954, 0.26130258, 0.27577711],
}

PRESETS = tuple(PUBLISHED_CONFIGS)


def special_tokens_of(preset: str) -> tuple[str, ...]:
    """The added tokens of ``preset`` in id order from 151643."""
    _check_preset(preset)
    return QWEN2_VL_SPECIAL_TOKENS + (QWEN25_VL_EXTRA_TOKENS if preset.startswith("qwen2.5") else ())


def _check_preset(preset: str) -> None:
    if preset not in PUBLISHED_CONFIGS:
        raise ValueError(f"unknown stand-in preset {preset!r}; known: {list(PRESETS)}")


def published_config(preset: str, layers: int | None = None) -> dict[str, Any]:
    """The config.json dict of ``preset``; ``layers`` replaces the decoder depth and the vision depth.

    With fewer vision blocks, Qwen2.5-VL's full-attention blocks keep the published period (every 8th block,
    the last one always full): ``[7, 15, ...]`` below the new depth, else the last block.
    """
    _check_preset(preset)
    cfg = copy.deepcopy(PUBLISHED_CONFIGS[preset])
    if layers is not None:
        if layers < 1:
            raise ValueError(f"layers must be >= 1, got {layers}")
        cfg["num_hidden_layers"] = layers
        cfg["max_window_layers"] = min(cfg["max_window_layers"], layers)
        cfg["vision_config"]["depth"] = layers
        if "fullatt_block_indexes" in cfg["vision_config"]:
            kept = [i for i in cfg["vision_config"]["fullatt_block_indexes"] if i < layers]
            cfg["vision_config"]["fullatt_block_indexes"] = kept or [layers - 1]
    return cfg


# ------------------------------------------------------------------------------------------------ tokenizer


def _filler_merges(vocab: dict[str, int], merges: list[tuple[str, str]], target: int, seed: int) -> None:
    """Extend a byte-level BPE (in place) with seeded merges of letter tokens until ``len(vocab) == target``.

    Each new token is the concatenation of two tokens already present (the second without the byte-level
    space ``Ġ``), so it is reachable by BPE; lengths stay at most 12 symbols. Filler tokens hold letters only,
    so they never change how digits, signs or punctuation of the contract split.
    """
    import numpy as np

    rng = np.random.RandomState(seed)

    def letters_only(t: str) -> bool:
        bare = t[1:] if t.startswith("Ġ") else t
        return bare.isascii() and bare.isalpha()

    # Pools of short pieces: heads up to 8 symbols, tails up to 4 (no leading space), so every new token has
    # at most 12 symbols and almost every draw is new (no rejection loop over long strings).
    heads = [t for t in vocab if letters_only(t) and len(t) <= 8]
    tails = [t for t in heads if not t.startswith("Ġ") and len(t) <= 4]
    while len(vocab) < target:
        # uniform draws in batches (one numpy call per 64k candidates; per-draw calls dominate otherwise)
        ua, ub = rng.random_sample(65536).tolist(), rng.random_sample(65536).tolist()
        for fa, fb in zip(ua, ub):
            a = heads[int(fa * len(heads))]
            b = tails[int(fb * len(tails))]
            new = a + b
            if new in vocab:
                continue
            vocab[new] = len(vocab)
            merges.append((a, b))
            if len(new) <= 8:
                heads.append(new)
                if len(new) <= 4 and not new.startswith("Ġ"):
                    tails.append(new)
            if len(vocab) == target:
                break


def build_qwen2_tokenizer(preset: str = "qwen2-vl-2b-instruct", seed: int = 0, corpus: Sequence[str] | None = None,
                          regular_tokens: int = QWEN2_REGULAR_TOKENS):
    """A transformers fast tokenizer with Qwen2's layout (see the module docstring).

    Args:
        preset: which release's special tokens to add.
        seed: seeds the filler merges (and the default corpus).
        corpus: texts BPE learns its first merges from (default: ``prompt_corpus(seed)``, KEPT's prompts).
        regular_tokens: size of the regular vocabulary (151,643 as published; smaller only for unit tests).

    Returns:
        ``PreTrainedTokenizerFast``: ``len() == regular_tokens + len(special_tokens_of(preset))``, eos
        ``<|im_end|>``, pad ``<|endoftext|>``, left padding, the Qwen2-VL-Instruct chat template.
    """
    from tokenizers import AddedToken, Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    from kept_lib.vlm.tokenizer import IM_END, PAD, QWEN2_SPLIT_PATTERN, QWEN2VL_CHAT_TEMPLATE

    if corpus is None:
        from kept_lib.vlm.prompts import prompt_corpus

        corpus = prompt_corpus(seed)

    def configured(model) -> Tokenizer:
        tok = Tokenizer(model)
        tok.normalizer = normalizers.NFC()
        tok.pre_tokenizer = pre_tokenizers.Sequence([
            pre_tokenizers.Split(Regex(QWEN2_SPLIT_PATTERN), behavior="isolated", invert=False),
            pre_tokenizers.ByteLevel(add_prefix_space=False, trim_offsets=False, use_regex=False),
        ])
        tok.decoder = decoders.ByteLevel()
        return tok

    learned = configured(models.BPE(unk_token=None, byte_fallback=False))
    trainer = trainers.BpeTrainer(vocab_size=min(regular_tokens, 8192), special_tokens=[],
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    learned.train_from_iterator(list(corpus), trainer)
    state = json.loads(learned.to_str())["model"]
    vocab: dict[str, int] = dict(state["vocab"])
    merges = [tuple(m.split(" ", 1)) if isinstance(m, str) else tuple(m) for m in state["merges"]]
    _filler_merges(vocab, merges, regular_tokens, seed)
    tok = configured(models.BPE(vocab=vocab, merges=merges, unk_token=None, byte_fallback=False))
    specials = special_tokens_of(preset)
    tok.add_special_tokens([AddedToken(t, special=t.startswith("<|"), normalized=False) for t in specials])
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, eos_token=IM_END, pad_token=PAD, unk_token=None,
                                   padding_side="left", model_max_length=32768, clean_up_tokenization_spaces=False,
                                   split_special_tokens=False)
    fast.chat_template = QWEN2VL_CHAT_TEMPLATE
    return fast


# ------------------------------------------------------------------------------------------------ writer


def write_standin_checkpoint(out_dir: Path, preset: str = "qwen2-vl-2b-instruct", *, layers: int | None = None,
                             seed: int = 0, max_shard_size: str = "4GB", init_device: str = "cpu",
                             log=None) -> dict[str, Any]:
    """Write a stand-in checkpoint folder for ``preset`` (see the module docstring), atomically.

    Args:
        out_dir: the folder to create; it must not exist (a finished stand-in is never overwritten).
        preset: ``qwen2-vl-2b-instruct`` or ``qwen2.5-vl-3b-instruct``.
        layers: decoder layers and vision blocks (None: the published depth).
        seed: seeds the weights and the tokenizer's filler merges.
        max_shard_size: safetensors shard size (the releases use ~4 GB shards: 2 for 2B, 2 for 3B).
        init_device: where the random weights are drawn ("cuda" is ~100x faster for the full depth; the
            draws then differ from CPU ones, the layout does not).

    Returns:
        A summary: preset, path, parameter counts, vocabulary sizes, shard files, wall seconds.

    Raises:
        FileExistsError: ``out_dir`` exists.
    """
    import torch
    from transformers import AutoConfig, Qwen2VLImageProcessor, Qwen2VLProcessor, Qwen2VLVideoProcessor

    from kept_lib.vlm.backbone import _model_class

    t0 = time.monotonic()
    out_dir = Path(out_dir)
    if out_dir.exists():
        raise FileExistsError(f"{out_dir} exists; a stand-in checkpoint is written into a new folder")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        cfg_dict = published_config(preset, layers)
        tokenizer = build_qwen2_tokenizer(preset, seed)
        ids = tokenizer.convert_tokens_to_ids
        for name, key in (("<|endoftext|>", "bos_token_id"), ("<|im_end|>", "eos_token_id"),
                          ("<|image_pad|>", "image_token_id"), ("<|vision_start|>", "vision_start_token_id")):
            if ids(name) != cfg_dict[key]:  # the published ids are what the config (and real weights) assume
                raise RuntimeError(f"stand-in tokenizer puts {name} at {ids(name)}, the release at {cfg_dict[key]}")
        (tmp / "config.json").write_text(json.dumps(cfg_dict, indent=2), encoding="utf-8")
        hf_cfg = AutoConfig.from_pretrained(str(tmp), local_files_only=True)
        on_cuda = torch.device(init_device).type == "cuda"
        with torch.random.fork_rng(devices=[torch.device(init_device)] if on_cuda else []), torch.device(init_device):
            torch.manual_seed(seed)
            model = _model_class(cfg_dict["model_type"])._from_config(hf_cfg, dtype=torch.bfloat16)
        n_params = sum(p.numel() for p in model.parameters())
        n_vision = sum(p.numel() for n, p in model.named_parameters() if ".visual." in f".{n}")
        model.save_pretrained(str(tmp), max_shard_size=max_shard_size)
        del model
        # save_pretrained writes the transformers-5 nested config; the release ships the flat one.
        (tmp / "config.json").write_text(json.dumps(cfg_dict, indent=2), encoding="utf-8")
        (tmp / "generation_config.json").write_text(json.dumps(PUBLISHED_GENERATION[preset], indent=2), encoding="utf-8")
        pp = dict(PUBLISHED_PREPROCESSOR)
        processor = Qwen2VLProcessor(image_processor=Qwen2VLImageProcessor(**pp), tokenizer=tokenizer,
                                     video_processor=Qwen2VLVideoProcessor(**pp), chat_template=tokenizer.chat_template)
        processor.save_pretrained(str(tmp))
        # The releases ship preprocessor_config.json and chat_template.json ({"chat_template": ...}), no
        # processor_config.json and no .jinja file (what transformers 5 writes): lay the folder out like them.
        for written in [*tmp.glob("*.jinja"), tmp / "processor_config.json", tmp / "video_preprocessor_config.json"]:
            written.unlink(missing_ok=True)
        (tmp / "preprocessor_config.json").write_text(json.dumps(
            {**pp, "image_processor_type": "Qwen2VLImageProcessor", "processor_class": "Qwen2VLProcessor"},
            indent=2), encoding="utf-8")
        (tmp / "chat_template.json").write_text(json.dumps({"chat_template": tokenizer.chat_template}, indent=2),
                                                encoding="utf-8")
        _publish_tokenizer_config(tmp, tokenizer)
        if not (tmp / "model.safetensors.index.json").is_file():  # one shard: name it like the sharded layout
            single = tmp / "model.safetensors"
            single.rename(tmp / "model-00001-of-00001.safetensors")
            from safetensors import safe_open

            with safe_open(str(tmp / "model-00001-of-00001.safetensors"), framework="pt") as sf:
                names = list(sf.keys())
            size = (tmp / "model-00001-of-00001.safetensors").stat().st_size
            (tmp / "model.safetensors.index.json").write_text(json.dumps(
                {"metadata": {"total_size": size}, "weight_map": {n: "model-00001-of-00001.safetensors" for n in names}},
                indent=2), encoding="utf-8")
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shards = sorted(p.name for p in out_dir.glob("*.safetensors"))
    summary = {
        "preset": preset, "path": str(out_dir), "layers": cfg_dict["num_hidden_layers"],
        "vision_depth": cfg_dict["vision_config"]["depth"], "parameters": n_params, "vision_parameters": n_vision,
        "tokenizer_len": len(tokenizer), "regular_tokens": tokenizer.vocab_size if hasattr(tokenizer, "vocab_size") else None,
        "embedding_rows": cfg_dict["vocab_size"], "shards": shards, "seed": seed,
        "wall_s": round(time.monotonic() - t0, 1),
    }
    (out_dir / "standin.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    if log is not None:
        log(f"stand-in {preset} ({summary['layers']} layers, {n_params / 1e9:.2f} B parameters) -> {out_dir}")
    return summary


def _publish_tokenizer_config(folder: Path, tokenizer) -> None:
    """Rewrite tokenizer_config.json the way the releases lay it out (added_tokens_decoder by id, Qwen2Tokenizer
    class, the additional special tokens), keeping what transformers needs to load it."""
    path = folder / "tokenizer_config.json"
    cfg = json.loads(path.read_text(encoding="utf-8"))
    added = {}
    for tid, tok in sorted(tokenizer.added_tokens_decoder.items()):
        added[str(tid)] = {"content": tok.content, "lstrip": False, "normalized": False, "rstrip": False,
                           "single_word": False, "special": bool(tok.special)}
    cfg.update({
        "add_prefix_space": False, "added_tokens_decoder": added, "bos_token": None,
        "additional_special_tokens": [t for t in QWEN2_VL_SPECIAL_TOKENS if t != "<|endoftext|>"],
        "clean_up_tokenization_spaces": False, "eos_token": "<|im_end|>", "pad_token": "<|endoftext|>",
        "padding_side": "left", "errors": "replace", "model_max_length": 32768, "split_special_tokens": False,
        "tokenizer_class": "Qwen2Tokenizer", "unk_token": None,
    })
    cfg.pop("chat_template", None)  # chat_template.json holds it, as in the releases
    path.write_text(json.dumps(cfg, indent=2), encoding="utf-8")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.support.vlm_standin",
                                 description="Write a random-weight stand-in of a Qwen2-VL / Qwen2.5-VL checkpoint.")
    ap.add_argument("out_dir", type=Path, help="folder to create (must not exist)")
    ap.add_argument("--preset", choices=PRESETS, default="qwen2-vl-2b-instruct")
    ap.add_argument("--layers", type=int, default=None, help="decoder layers = vision blocks (default: published depth)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-shard-size", default="4GB")
    args = ap.parse_args(argv)
    if args.layers is not None and args.layers < 1:
        print(f"kept: --layers must be >= 1, got {args.layers}", file=sys.stderr)
        return 2
    try:
        summary = write_standin_checkpoint(args.out_dir, args.preset, layers=args.layers, seed=args.seed,
                                           max_shard_size=args.max_shard_size,
                                           log=lambda m: print(m, file=sys.stderr))
    except FileExistsError as e:
        print(f"kept: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

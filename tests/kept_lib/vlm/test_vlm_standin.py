"""Stand-in checkpoints (tests.support.vlm_standin): the published layout of Qwen2-VL-2B / Qwen2.5-VL-3B loads and
trains through KEPT's loaders (issue 19)."""

from __future__ import annotations

import json

import pytest

from tests.support.vlm_standin import (
    PUBLISHED_CONFIGS,
    QWEN2_EMBEDDING_ROWS,
    QWEN2_REGULAR_TOKENS,
    build_qwen2_tokenizer,
    published_config,
    special_tokens_of,
)


@pytest.mark.parametrize("preset", list(PUBLISHED_CONFIGS))
def test_small_tokenizer_has_qwen_layout(preset):
    corpus = ['Past states: 3.0 s ago (-12.3, 0.4, 25.1). {"0.5 seconds": {"x": 1.5, "y": -0.2, "velocity": 20.0}}'] * 4
    tok = build_qwen2_tokenizer(preset, corpus=corpus, regular_tokens=1200)
    specials = special_tokens_of(preset)
    assert len(tok) == 1200 + len(specials)
    for i, t in enumerate(specials):  # special tokens right after the regular vocabulary, in Qwen's order
        assert tok.convert_tokens_to_ids(t) == 1200 + i
    pieces = tok.tokenize(' {"x": -12.3, "velocity": 105.0}')
    digits = [p for p in pieces if any(c.isdigit() for c in p)]
    assert digits == list("1231050")  # Qwen2's split: every digit its own token
    assert tok.decode(tok(' {"x": -12.3}')["input_ids"]) == ' {"x": -12.3}'
    text = tok.apply_chat_template([{"role": "user", "content": "hi"}], tokenize=False, add_generation_prompt=True)
    assert text.endswith("<|im_start|>assistant\n") and text.startswith("<|im_start|>system\n")


def test_published_config_sizes():
    full = published_config("qwen2-vl-2b-instruct")
    assert (full["hidden_size"], full["num_hidden_layers"], full["vocab_size"]) == (1536, 28, QWEN2_EMBEDDING_ROWS)
    assert (full["eos_token_id"], full["image_token_id"], full["vision_start_token_id"]) == (151645, 151655, 151652)
    small = published_config("qwen2.5-vl-3b-instruct", layers=2)
    assert small["num_hidden_layers"] == small["vision_config"]["depth"] == 2
    assert small["hidden_size"] == 2048 and small["vision_config"]["fullatt_block_indexes"] == [1]
    assert PUBLISHED_CONFIGS["qwen2.5-vl-3b-instruct"]["num_hidden_layers"] == 36  # the table is not mutated
    with pytest.raises(ValueError, match="unknown stand-in preset"):
        published_config("llava")


@pytest.mark.slow
def test_standin_checkpoint_loads_and_trains_like_a_release(tmp_path):
    """A 1-layer stand-in with the real widths, the 151,643 + 14 token vocabulary and the published files
    loads through load_vlm (Auto classes), keeps its tied 151,936-row head, counts its parameters from the
    shard headers, and the paper's policy trains exactly LoRA on every LM linear layer."""
    import torch

    from kept_lib.finetune.config import StageCConfig
    from kept_lib.finetune.lora import apply_trainable, expected_trainable_names, trainable_parameter_names
    from kept_lib.vlm.backbone import count_parameters_safetensors, load_vlm
    from tests.support.vlm_standin import write_standin_checkpoint

    out = tmp_path / "Qwen2-VL-2B-Instruct"
    summary = write_standin_checkpoint(out, layers=1, max_shard_size="200MB")
    names = {p.name for p in out.iterdir()}
    assert {"config.json", "generation_config.json", "preprocessor_config.json", "tokenizer.json",
            "tokenizer_config.json", "chat_template.json", "model.safetensors.index.json"} <= names
    shards = sorted(n for n in names if n.endswith(".safetensors"))
    assert len(shards) > 1 and all(n.startswith("model-0000") for n in shards)
    index = json.loads((out / "model.safetensors.index.json").read_text())
    assert "model.embed_tokens.weight" in index["weight_map"]  # the published tensor names
    assert any(k.startswith("visual.blocks.0.") for k in index["weight_map"])
    pre = json.loads((out / "preprocessor_config.json").read_text())
    assert (pre["min_pixels"], pre["max_pixels"]) == (3136, 12845056)
    tcfg = json.loads((out / "tokenizer_config.json").read_text())
    assert tcfg["added_tokens_decoder"]["151644"]["content"] == "<|im_start|>"

    model, proc = load_vlm(out, device="cpu")
    tok = proc.tokenizer
    assert len(tok) == QWEN2_REGULAR_TOKENS + 14 == summary["tokenizer_len"]
    assert [tok.convert_tokens_to_ids(t) for t in ("<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|image_pad|>")] \
        == [151643, 151644, 151645, 151655]
    assert proc.image_token_id == model.config.image_token_id == 151655
    emb = model.get_input_embeddings().weight
    assert emb.shape == (QWEN2_EMBEDDING_ROWS, 1536) and model.lm_head.weight is emb
    counts = count_parameters_safetensors(out)
    assert counts["parameters"] == sum(p.numel() for p in model.parameters()) == summary["parameters"]
    with torch.inference_mode():
        ids = tok("Predict the car's trajectory.", return_tensors="pt")["input_ids"]
        assert model(input_ids=ids).logits.shape == (1, ids.shape[1], QWEN2_EMBEDDING_ROWS)
    cfg = StageCConfig()
    expected = expected_trainable_names(model, cfg)
    got = trainable_parameter_names(apply_trainable(model, cfg))
    assert got == expected and len(got) == 1 * 7 * 2
    assert all(".language_model.layers.0." in n and ".lora_" in n for n in got)
    with pytest.raises(FileExistsError):
        write_standin_checkpoint(out, layers=1)

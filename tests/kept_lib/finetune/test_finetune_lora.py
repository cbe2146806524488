"""The freeze policy: exactly which parameters train in each stage (STYLE item 19)."""

from __future__ import annotations

import pytest
import torch
from _finetune_helpers import tiny_qwen2vl
from pydantic import ValidationError

from kept_lib.config import PipelineConfig
from kept_lib.finetune.config import StageAConfig, StageBConfig, StageCConfig
from kept_lib.finetune.lora import (
    apply_trainable,
    component_of,
    count_parameters,
    expected_trainable_names,
    merge_lora,
    trainable_parameter_names,
)

PROJ = ["self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj", "self_attn.o_proj",
        "mlp.gate_proj", "mlp.up_proj", "mlp.down_proj"]


def _llm_lora_names(n_layers: int, projs=PROJ) -> set[str]:
    return {
        f"model.language_model.layers.{i}.{p}.lora_{ab}.default.weight"
        for i in range(n_layers) for p in projs for ab in "AB"
    }


@pytest.mark.parametrize("cfg_cls", [StageAConfig, StageBConfig, StageCConfig])
def test_default_policy_trains_exactly_llm_lora(cfg_cls):
    model = apply_trainable(tiny_qwen2vl(), cfg_cls())
    names = set(trainable_parameter_names(model))
    assert names == _llm_lora_names(2)  # 2 layers x 7 linears x (A, B), nothing else
    assert not any(component_of(n) in ("vision_tower", "merger", "lm_head", "embed_tokens") for n in names)
    counts = count_parameters(model)
    assert counts["trainable"] == counts["trainable_language_model"] > 0
    # the frozen base weights really are frozen
    frozen = [n for n, p in model.named_parameters() if not p.requires_grad]
    assert any("visual.merger" in n for n in frozen) and any("lm_head" in n for n in frozen)


@pytest.mark.parametrize("stage", ["stage_a", "stage_b", "stage_c"])
def test_demo_configs_keep_the_pretrained_head(stage):
    """After `pretrain` the demo's Stages A-C are LoRA on the LM only, as in the paper (docs/finetune.md lever (n))."""
    cfg = getattr(PipelineConfig(), stage)  # the demo's (kept_lib.config.DEMO_SECTIONS)
    names = set(trainable_parameter_names(apply_trainable(tiny_qwen2vl(), cfg)))
    assert names == _llm_lora_names(2)


def test_policy_is_data_merger_full_and_subset_targets():
    cfg = StageCConfig(trainable={"vision_tower": "frozen", "merger": "full", "language_model": "lora"},
                       target_modules=["q_proj", "v_proj"])
    base = tiny_qwen2vl()
    expected = expected_trainable_names(base, cfg)
    model = apply_trainable(base, cfg)
    names = set(trainable_parameter_names(model))
    assert names == set(expected)
    merger = {n for n in names if component_of(n) == "merger"}
    assert merger == {"model.visual.merger.ln_q.weight", "model.visual.merger.ln_q.bias",
                      "model.visual.merger.mlp.0.weight", "model.visual.merger.mlp.0.bias",
                      "model.visual.merger.mlp.2.weight", "model.visual.merger.mlp.2.bias"}
    assert names - merger == _llm_lora_names(2, ["self_attn.q_proj", "self_attn.v_proj"])


def test_vision_lora_targets_vision_linears_only():
    cfg = StageAConfig(trainable={"vision_tower": "lora", "language_model": "frozen"}, target_modules=["all"])
    names = set(trainable_parameter_names(apply_trainable(tiny_qwen2vl(), cfg)))
    assert names and all(component_of(n) == "vision_tower" and ".lora_" in n for n in names)
    assert not any("merger" in n for n in names)


def test_backward_reaches_every_trainable_parameter_and_no_frozen_one():
    model = apply_trainable(tiny_qwen2vl(), StageCConfig())
    # make lora_B non-zero so lora_A gets gradient too
    with torch.no_grad():
        for n, p in model.named_parameters():
            if "lora_B" in n:
                p.normal_(0, 0.1)
    ids = torch.randint(3, 80, (2, 12), generator=torch.Generator().manual_seed(0))
    out = model(input_ids=ids, attention_mask=torch.ones_like(ids))
    out.logits.float().pow(2).mean().backward()
    for n, p in model.named_parameters():
        if p.requires_grad:
            assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, n
        else:
            assert p.grad is None, n


def test_merge_matches_adapter_output_and_adapter_reloads(tmp_path):
    torch.manual_seed(1)
    model = apply_trainable(tiny_qwen2vl(), StageCConfig())
    with torch.no_grad():
        for n, p in model.named_parameters():
            if "lora_B" in n:
                p.normal_(0, 0.2)
    ids = torch.randint(3, 80, (1, 10), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        ref = model(input_ids=ids).logits
    model.save_pretrained(tmp_path / "adapter")
    assert (tmp_path / "adapter" / "adapter_model.safetensors").is_file()
    merged = merge_lora(model)
    assert not any("lora_" in n for n, _ in merged.named_parameters())
    with torch.no_grad():
        torch.testing.assert_close(merged(input_ids=ids).logits, ref, atol=1e-5, rtol=1e-4)
    # keep-one-adapter: reloading the adapter on a fresh base gives the same function, trainable
    again = apply_trainable(tiny_qwen2vl(), StageCConfig(merge_previous=False), adapter_dir=tmp_path / "adapter")
    assert set(trainable_parameter_names(again)) == _llm_lora_names(2)
    with torch.no_grad():
        torch.testing.assert_close(again(input_ids=ids).logits, ref, atol=1e-5, rtol=1e-4)


def test_reloading_an_adapter_with_other_targets_is_refused(tmp_path):
    apply_trainable(tiny_qwen2vl(), StageBConfig(target_modules=["q_proj"])).save_pretrained(tmp_path / "a")
    with pytest.raises(ValueError, match="targets"):
        apply_trainable(tiny_qwen2vl(), StageCConfig(merge_previous=False), adapter_dir=tmp_path / "a")


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"lr": 0}, "lr"),
        ({"epochs": 0}, "epochs"),  # StageCConfig redefines epochs: the base class's check must still apply
        ({"lora_dropout": 1.0}, "lora_dropout"),
        ({"warmup_ratio": 1.0}, "warmup_ratio"),
        ({"grad_accum": 0}, "grad_accum"),
        ({"trainable": {"vision": "lora"}}, "unknown components"),
        ({"trainable": {"language_model": "frozen"}}, "nothing would train"),
        ({"target_modules": []}, "target_modules"),
        ({"top_k": -1}, "top_k"),
        ({"surprise": 1}, "surprise"),
    ],
)
def test_config_validation_names_the_field(kwargs, field):
    with pytest.raises(ValidationError, match=field):
        StageCConfig(**kwargs)


def test_paper_defaults():
    a, b, c = StageAConfig(), StageBConfig(), StageCConfig()
    assert (a.epochs, b.epochs, c.epochs) == (5, 10, 10)
    for cfg in (a, b, c):
        assert (cfg.lr, cfg.warmup_ratio, cfg.scheduler) == (1e-4, 0.1, "cosine")
        assert (cfg.lora_rank, cfg.lora_alpha, cfg.lora_dropout) == (8, 16, 0.0)
        assert cfg.effective_batch_size == 8 and cfg.merge_previous and cfg.enabled
    assert c.top_k == 2 and StageCConfig(top_k=0).top_k == 0


def test_tied_head_full_trains_the_shared_tensor_once():
    from transformers import Qwen2VLForConditionalGeneration

    base = tiny_qwen2vl()
    cfg_t = base.config
    cfg_t.tie_word_embeddings = True
    tied = Qwen2VLForConditionalGeneration(cfg_t)
    assert tied.lm_head.weight is tied.model.language_model.embed_tokens.weight
    cfg = StageCConfig(trainable={"vision_tower": "frozen", "merger": "frozen", "language_model": "lora", "lm_head": "full"})
    model = apply_trainable(tied, cfg)
    names = set(trainable_parameter_names(model))
    assert names == _llm_lora_names(2) | {"model.language_model.embed_tokens.weight"}
    assert names == set(expected_trainable_names(Qwen2VLForConditionalGeneration(cfg_t), cfg))


def test_lora_on_a_tied_head_is_refused_and_on_an_untied_head_merges_without_moving_embeddings():
    """Merging LoRA on a tied head would fold its delta into the input embeddings too (peft #2018)."""
    from transformers import Qwen2VLForConditionalGeneration

    cfg = StageCConfig(trainable={"vision_tower": "frozen", "merger": "frozen", "language_model": "frozen",
                                  "lm_head": "lora"}, target_modules=["lm_head"])
    base = tiny_qwen2vl()
    tied_cfg = base.config
    tied_cfg.tie_word_embeddings = True
    with pytest.raises(ValueError, match="lm_head: lora"):
        apply_trainable(Qwen2VLForConditionalGeneration(tied_cfg), cfg)

    untied = tiny_qwen2vl()
    assert untied.lm_head.weight is not untied.model.language_model.embed_tokens.weight
    emb_before = untied.model.language_model.embed_tokens.weight.detach().clone()
    head_before = untied.lm_head.weight.detach().clone()
    model = apply_trainable(untied, cfg)
    assert set(trainable_parameter_names(model)) == {"lm_head.lora_A.default.weight", "lm_head.lora_B.default.weight"}
    with torch.no_grad():
        model.base_model.model.lm_head.lora_B.default.weight.normal_()  # a trained (non-zero) delta
    merged = merge_lora(model)
    assert torch.equal(merged.model.language_model.embed_tokens.weight, emb_before)
    assert not torch.allclose(merged.lm_head.weight, head_before)


def test_full_component_cannot_be_carried_by_one_adapter():
    with pytest.raises(ValidationError, match="merge_previous"):
        StageCConfig(merge_previous=False, trainable={"language_model": "lora", "lm_head": "full"})


def test_adapter_config_lists_targets_in_one_order(tmp_path):
    # peft writes its target set in string-hash order (random per process); a recompute must write the same bytes
    import json

    fresh = apply_trainable(tiny_qwen2vl(), StageCConfig())
    fresh.save_pretrained(tmp_path / "fresh")
    targets = json.loads((tmp_path / "fresh" / "adapter_config.json").read_text())["target_modules"]
    assert len(targets) == 2 * len(PROJ) and targets == sorted(targets)
    continued = apply_trainable(tiny_qwen2vl(), StageCConfig(merge_previous=False), adapter_dir=tmp_path / "fresh")
    continued.save_pretrained(tmp_path / "continued")
    assert json.loads((tmp_path / "continued" / "adapter_config.json").read_text())["target_modules"] == targets

"""The tiny Qwen2-VL: a real Qwen2-VL model and processor, deterministic by seed, loadable like real weights."""

import torch

from kept_lib.vlm.backbone import load_vlm
from kept_lib.vlm.config import VLMConfig
from kept_lib.vlm.tiny_vlm import build_tiny_vlm


def test_tiny_model_is_qwen2vl_and_round_trips(tiny_model_dir, tiny_vlm, tiny_cfg):
    from transformers import Qwen2VLForConditionalGeneration, Qwen2VLProcessor

    model, processor = tiny_vlm
    assert isinstance(model, Qwen2VLForConditionalGeneration) and isinstance(processor, Qwen2VLProcessor)
    assert not model.training and processor.tokenizer.padding_side == "left"
    assert model.config.text_config.hidden_size == tiny_cfg.tiny_hidden_size
    assert model.config.image_token_id == processor.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    assert len(processor.tokenizer) <= model.config.text_config.vocab_size
    for f in ("config.json", "model.safetensors", "tokenizer.json", "processor_config.json", "chat_template.jinja"):
        assert (tiny_model_dir / f).is_file(), f
    # same seed -> same weights (deterministic init), and a reload gives identical logits
    m2, _ = load_vlm(tiny_model_dir, device="cpu", dtype=torch.float32)
    ids = torch.randint(20, len(processor.tokenizer), (2, 12), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        a, b = model(input_ids=ids).logits, m2(input_ids=ids).logits
    assert torch.equal(a, b) and torch.isfinite(a).all()


def test_build_is_deterministic_by_seed(tmp_path):
    cfg = VLMConfig(tiny_hidden_size=32, tiny_intermediate_size=64, tiny_num_layers=1, tiny_vision_embed_dim=32, tiny_vocab_size=600)
    from safetensors.torch import load_file

    a = load_file(build_tiny_vlm(tmp_path / "a", cfg) / "model.safetensors")
    b = load_file(build_tiny_vlm(tmp_path / "b", cfg) / "model.safetensors")
    c = load_file(build_tiny_vlm(tmp_path / "c", cfg.model_copy(update={"seed": 1})) / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a if a[k].ndim == 2)

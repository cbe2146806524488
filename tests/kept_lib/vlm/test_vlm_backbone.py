import json
import logging

import pytest
import torch

from kept_lib.stage_api import ArtifactView, StageContext, StageInputError
from kept_lib.vlm import backbone
from kept_lib.vlm.config import VLMConfig


def test_select_device_cpu():
    dev, dt = backbone.select_device("cpu")
    assert dev.type == "cpu" and dt == torch.float32
    dev, dt = backbone.select_device("auto")
    assert (dev.type, dt) in {("cuda", torch.bfloat16), ("mps", torch.float32), ("cpu", torch.float32)}
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="cuda"):
            backbone.select_device("cuda")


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
    m2, _ = backbone.load_vlm(tiny_model_dir, device="cpu", dtype=torch.float32)
    ids = torch.randint(20, len(processor.tokenizer), (2, 12), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        a, b = model(input_ids=ids).logits, m2(input_ids=ids).logits
    assert torch.equal(a, b) and torch.isfinite(a).all()


def test_build_is_deterministic_by_seed(tmp_path):
    cfg = VLMConfig(tiny_hidden_size=32, tiny_intermediate_size=64, tiny_num_layers=1, tiny_vision_embed_dim=32, tiny_vocab_size=600)
    from safetensors.torch import load_file

    a = load_file(backbone.build_tiny_vlm(tmp_path / "a", cfg) / "model.safetensors")
    b = load_file(backbone.build_tiny_vlm(tmp_path / "b", cfg) / "model.safetensors")
    c = load_file(backbone.build_tiny_vlm(tmp_path / "c", cfg.model_copy(update={"seed": 1})) / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a if a[k].ndim == 2)


def test_every_parameter_gets_a_gradient(tiny_model_dir, tiny_cfg):
    import numpy as np
    from PIL import Image

    model, processor = backbone.load_vlm(tiny_model_dir, device="cpu", dtype=torch.float32, for_training=True)
    assert model.training and processor.tokenizer.padding_side == "right"
    img = Image.fromarray(np.random.RandomState(0).randint(0, 255, (56, 56, 3), dtype=np.uint8))
    msgs = [{"role": "user", "content": [{"type": "image", "image": img}, {"type": "text", "text": "go"}]},
            {"role": "assistant", "content": [{"type": "text", "text": "{}"}]}]
    text = processor.apply_chat_template(msgs, tokenize=False)
    batch = processor(text=[text], images=[img], return_tensors="pt")
    out = model(**batch, labels=batch["input_ids"])
    out.loss.backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or not torch.isfinite(p.grad).all())]
    assert torch.isfinite(out.loss) and not missing, missing


def test_load_vlm_missing_path_names_it(tmp_path):
    with pytest.raises(StageInputError, match="does not exist"):
        backbone.load_vlm(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(StageInputError, match="config.json"):
        backbone.load_vlm(tmp_path / "empty")


def _ctx(tmp_path, cfg):
    out = tmp_path / "out"
    out.mkdir()
    return StageContext(stage="backbone", config=cfg, parents={}, out_dir=out, sections={"vlm": cfg},
                        log=logging.getLogger("test"), show_progress=False)


def test_backbone_stage_tiny(tmp_path):
    cfg = VLMConfig(tiny_hidden_size=32, tiny_intermediate_size=64, tiny_num_layers=1, tiny_vision_embed_dim=32, tiny_vocab_size=600)
    ctx = _ctx(tmp_path, cfg)
    summary = backbone.run_backbone_stage(ctx)
    json.dumps(summary)
    assert summary["model_type"] == "qwen2_vl" and summary["source"] == "tiny"
    assert summary["parameters"] == summary["vision_parameters"] + summary["language_parameters"] > 0
    assert summary["tokens_per_image"] == 4 and summary["vocab_size"] <= summary["model_vocab_size"]
    view = ArtifactView("backbone", "k", ctx.out_dir, {"summary": summary})
    path = backbone.resolve_model_source(cfg, view)
    assert path == (ctx.out_dir / "model").resolve()
    model, _ = backbone.load_vlm(path, device="cpu", dtype=torch.float32)
    assert sum(p.numel() for p in model.parameters()) == summary["parameters"]


def test_backbone_stage_local_checkpoint_is_recorded_not_copied(tmp_path, tiny_model_dir):
    cfg = VLMConfig(model=str(tiny_model_dir))
    ctx = _ctx(tmp_path, cfg)
    summary = backbone.run_backbone_stage(ctx)
    assert summary["source"] == "local" and not (ctx.out_dir / "model").exists()
    view = ArtifactView("backbone", "k", ctx.out_dir, {})
    assert backbone.resolve_model_source(cfg, view) == tiny_model_dir.resolve()
    with pytest.raises(StageInputError, match="tiny"):
        backbone.resolve_model_source(VLMConfig(), view)


def test_backbone_stage_missing_local_path(tmp_path):
    with pytest.raises(StageInputError, match="does not exist"):
        backbone.run_backbone_stage(_ctx(tmp_path, VLMConfig(model=str(tmp_path / "Qwen2-VL-2B"))))

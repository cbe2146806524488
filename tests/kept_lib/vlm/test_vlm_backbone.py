import json
import logging

import pytest
import torch

from kept_lib.engine.stage_api import ArtifactView, StageContext, StageInputError
from kept_lib.vlm import backbone
from kept_lib.vlm.config import VLMConfig
from kept_lib.vlm.stage import run_backbone_stage


def test_select_device_cpu():
    dev, dt = backbone.select_device("cpu")
    assert dev.type == "cpu" and dt == torch.float32
    dev, dt = backbone.select_device("auto")
    assert (dev.type, dt) in {("cuda", torch.bfloat16), ("mps", torch.float32), ("cpu", torch.float32)}
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="cuda"):
            backbone.select_device("cuda")


def test_cpu_threads_one_for_tiny_micro_batches_of_one_else_torch_default():
    tiny = VLMConfig()
    assert backbone.cpu_threads_for(tiny) == 1 and backbone.cpu_threads_for(tiny, train_batch_size=1) == 1
    assert backbone.cpu_threads_for(tiny, train_batch_size=8) is None  # pretrain's micro-batches of 8
    assert backbone.cpu_threads_for(VLMConfig(cpu_threads=3), train_batch_size=8) == 3  # explicit wins
    assert backbone.cpu_threads_for(VLMConfig(model="/models/x")) is None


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
    summary = run_backbone_stage(ctx)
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
    summary = run_backbone_stage(ctx)
    assert summary["source"] == "local" and not (ctx.out_dir / "model").exists()
    view = ArtifactView("backbone", "k", ctx.out_dir, {})
    assert backbone.resolve_model_source(cfg, view) == tiny_model_dir.resolve()
    with pytest.raises(StageInputError, match="tiny"):
        backbone.resolve_model_source(VLMConfig(), view)


def test_backbone_stage_missing_local_path(tmp_path):
    with pytest.raises(StageInputError, match="does not exist"):
        run_backbone_stage(_ctx(tmp_path, VLMConfig(model=str(tmp_path / "Qwen2-VL-2B"))))

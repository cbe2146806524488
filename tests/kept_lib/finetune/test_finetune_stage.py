"""The stage functions end to end on a miniature world: A -> B -> C, fallbacks, one-adapter mode, resume."""

from __future__ import annotations

import json
import shutil

import pandas as pd
import pytest
from _finetune_helpers import make_world, write_stage_inputs
from _simulated_kill import SimulatedKill, kill_after_checkpoint

import kept_lib.finetune.recipe as recipe
import kept_lib.finetune.stage as stage_mod
from kept_lib.finetune.config import StageAConfig, StageBConfig, StageCConfig
from kept_lib.finetune import train as train_mod
from kept_lib.engine.stage_api import ArtifactView, StageContext, StageInputError
from kept_lib.vlm.config import VLMConfig

FAST = dict(epochs=1, lr=2e-3, per_device_batch_size=2, grad_accum=2, checkpoint_every_steps=1, val_limit=2,
            trainable={"language_model": "lora", "lm_head": "full"})


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    data = root / "dataset" / "d0" / "nuscenes"
    data.mkdir(parents=True)
    tables = make_world(data, n_scenes=2, clips_per_scene=2, seed=0)
    write_stage_inputs(root, tables, vqa=True)
    return root


@pytest.fixture(autouse=True)
def _dataroot(monkeypatch, store):
    monkeypatch.setattr(recipe, "get_dataroot", lambda view: (view.path / "nuscenes", "v1.0-synthetic"))


def view(root, stage, key):
    return ArtifactView(stage=stage, key=key, path=root / stage / key, manifest={})


def run(root, stage, cfg, parents, key, ckpt=None, **kw):
    out = root / stage / key
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    ctx = StageContext(stage=stage, config=cfg, parents={p: view(root, *p_k) for p, p_k in parents.items()},
                       out_dir=out, sections={"vlm": VLMConfig(), stage: cfg}, show_progress=False)
    if ckpt is not None:
        ctx.checkpoint_dir = ckpt  # what the store provides (falls back to out_dir without it)
    fn = {"stage_a": stage_mod.run_stage_a, "stage_b": stage_mod.run_stage_b, "stage_c": stage_mod.run_stage_c}[stage]
    # the model it starts from is the parent that is neither data nor retrieval (in a run, the DAG's `start=`)
    models = [p for p in parents if p not in ("dataset", "clips", "retrieve")]
    if models:
        kw["start"] = ctx.parents[models[0]]
    return fn(ctx, **kw), out


BASE = {"dataset": ("dataset", "d0"), "clips": ("clips", "c0")}


@pytest.mark.slow
def test_three_stages_chain_and_write_their_artifacts(store):
    from kept_lib.vlm.backbone import load_vlm

    sa, a = run(store, "stage_a", StageAConfig(max_samples=8, **FAST), {**BASE, "backbone": ("backbone", "b0")}, "a0")
    assert sa["n_train"] == 8 and sa["total_steps"] == 2 and sa["start_from"].startswith("backbone/")
    assert set(sa["tasks"]) <= {"classify", "size", "distance"}
    sb, b = run(store, "stage_b", StageBConfig(max_samples=4, **FAST), {**BASE, "stage_a": ("stage_a", "a0")}, "b0")
    assert sb["start_from"].startswith("stage_a/") and sb["n_train"] == 4
    sc, c = run(store, "stage_c", StageCConfig(max_samples=4, top_k=2, **FAST),
                {**BASE, "stage_b": ("stage_b", "b0"), "retrieve": ("retrieve", "r0")}, "c0")
    assert sc["start_from"].startswith("stage_b/") and sc["tokens_mean_image_tokens"] == 4 * 21
    for out, summary in ((a, sa), (b, sb), (c, sc)):
        for f in ("data/train.jsonl", "data/val.jsonl", "data/llamafactory/dataset_info.json",
                  "adapter/adapter_model.safetensors", "adapter/adapter_config.json",
                  "model/config.json", "model/model.safetensors", "curves.parquet", "curves.png",
                  "lineage.json", "trainable.json"):
            assert (out / f).is_file(), (out, f)
        assert not (out / "checkpoints").exists()  # the fallback checkpoint folder is cleaned up
        json.dumps(summary)
        assert summary["final_train_loss"] > 0 and summary["n_val"] > 0 and summary["final_val_loss"] > 0
        df = pd.read_parquet(out / "curves.parquet")
        assert df["train_loss"].notna().sum() == summary["total_steps"]
        assert not any(p.endswith((".bin", ".pt", ".pkl")) for p in map(str, out.rglob("*")))
    lineage = json.loads((c / "lineage.json").read_text())
    assert lineage["parent"] == {"stage": "stage_b", "key": "b0"} and lineage["adapter_base"]["key"] == "b0"
    trainable = json.loads((c / "trainable.json").read_text())["parameters"]
    assert all(".lora_" in n or n == "model.language_model.embed_tokens.weight" for n in trainable)
    model, proc = load_vlm(c / "model", device="cpu")  # the merged model loads like the backbone
    assert not any("lora" in n for n, _ in model.named_parameters())
    assert proc.tokenizer.convert_tokens_to_ids("<|im_end|>") is not None
    assert sc["cpu_threads"] is None  # micro-batches of 2: torch's default threads (cpu_threads_for)


@pytest.mark.slow
def test_saved_model_reproduces_the_trained_val_loss(store):
    """model/ (merged LoRA + trained tied head, saved and reloaded) scores data/val.jsonl as in training."""
    import torch

    from kept_lib.finetune.encoding import EncodedSFTDataset, SFTEncoder
    from kept_lib.finetune.loss import evaluate_loss
    from kept_lib.finetune.sft_files import read_jsonl
    from kept_lib.vlm.backbone import load_vlm

    sc, c = run(store, "stage_c", StageCConfig(max_samples=4, top_k=1, **{**FAST, "epochs": 2, "per_device_batch_size": 1, "grad_accum": 1}),
                {**BASE, "backbone": ("backbone", "b0"), "retrieve": ("retrieve", "r0")}, "c_reload")
    model, proc = load_vlm(c / "model", device="cpu", dtype=torch.float32, for_training=True)
    assert model.lm_head.weight.data_ptr() == model.model.language_model.embed_tokens.weight.data_ptr()
    enc = SFTEncoder(proc, store / "dataset" / "d0" / "nuscenes", VLMConfig().image_size)
    val = EncodedSFTDataset(read_jsonl(c / "data" / "val.jsonl"), enc)
    loss = evaluate_loss(model, val, enc.pad_id, 2, torch.device("cpu"), torch.float32)
    assert sc["first_val_loss"] - sc["final_val_loss"] > 0.1  # it trained
    assert loss == pytest.approx(sc["final_val_loss"], rel=1e-4)


def test_stage_c_falls_back_to_the_backbone_and_k0_needs_no_retrieval(store):
    sc, c = run(store, "stage_c", StageCConfig(max_samples=2, top_k=0, **FAST),
                {**BASE, "backbone": ("backbone", "b0")}, "c_bb")
    assert sc["start_from"] == "backbone/b0" and sc["tokens_mean_image_tokens"] == 4 * 7


@pytest.mark.slow
def test_one_adapter_mode_continues_the_parent_adapter_on_its_base(store):
    lora_only = {**FAST, "trainable": {"language_model": "lora"}}
    run(store, "stage_b", StageBConfig(max_samples=2, **lora_only), {**BASE, "backbone": ("backbone", "b0")}, "b1")
    sc, c = run(store, "stage_c", StageCConfig(max_samples=2, top_k=0, merge_previous=False, **lora_only),
                {**BASE, "stage_b": ("stage_b", "b1")}, "c1")
    lineage = json.loads((c / "lineage.json").read_text())
    assert lineage["continued_adapter"] and lineage["adapter_base"] == {"stage": "backbone", "key": "b0"}


@pytest.mark.slow
def test_interrupted_stage_resumes_from_its_checkpoint(store, tmp_path, monkeypatch):
    cfg = StageBConfig(max_samples=8, **{**FAST, "epochs": 2})
    ref, _ = run(store, "stage_b", cfg, {**BASE, "backbone": ("backbone", "b0")}, "r_ref", ckpt=tmp_path / "ref")
    with monkeypatch.context() as m:
        kill_after_checkpoint(m, train_mod, step=1)
        with pytest.raises(SimulatedKill):
            run(store, "stage_b", cfg, {**BASE, "backbone": ("backbone", "b0")}, "r1", ckpt=tmp_path / "ck")
    again, _ = run(store, "stage_b", cfg, {**BASE, "backbone": ("backbone", "b0")}, "r1", ckpt=tmp_path / "ck")
    assert again["resumed_from_step"] == 1 and again["steps_done"] == ref["steps_done"] == 2
    assert again["final_train_loss"] == pytest.approx(ref["final_train_loss"], rel=1e-5)
    assert again["final_val_loss"] == pytest.approx(ref["final_val_loss"], rel=1e-5)


def test_bad_inputs_raise_stage_input_errors(store):
    with pytest.raises(StageInputError, match="needs parent artifact 'start'"):
        run(store, "stage_b", StageBConfig(max_samples=2, **FAST), dict(BASE), "bad0")
    with pytest.raises(StageInputError, match="retrieve"):
        run(store, "stage_c", StageCConfig(max_samples=2, top_k=1, **FAST), {**BASE, "backbone": ("backbone", "b0")},
            "bad1")
    with pytest.raises(StageInputError, match="disabled"):
        run(store, "stage_a", StageAConfig(enabled=False, **FAST), {**BASE, "backbone": ("backbone", "b0")}, "bad2")
    # the tiny backbone ties its head to the embeddings: LoRA on that head cannot be merged faithfully
    head_lora = {**FAST, "trainable": {"language_model": "lora", "lm_head": "lora"}, "target_modules": ["all"]}
    with pytest.raises(StageInputError, match="stage 'stage_a': trainable.lm_head: lora on a head tied"):
        run(store, "stage_a", StageAConfig(max_samples=2, **head_lora), {**BASE, "backbone": ("backbone", "b0")},
            "bad3")


@pytest.mark.parametrize("preset", ["head_full", "lora_only"])
def test_adapter_through_plain_peft_is_the_stage_model(store, preset):
    """What a stage ships loads with plain transformers + peft and is the model it trained: base +
    adapter/ merged by peft equals model/ (head_full: the tied head/embedding trained fully travels in the
    adapter as a modules_to_save entry, as without `pretrain`; lora_only: the paper's and the demo's policy)."""
    import torch
    from peft import PeftModel
    from transformers import Qwen2VLForConditionalGeneration

    from kept_lib.config import PipelineConfig

    head_full = {"vision_tower": "frozen", "merger": "frozen", "language_model": "lora", "lm_head": "full"}
    trainable = head_full if preset == "head_full" else PipelineConfig().stage_c.trainable
    cfg = StageCConfig(max_samples=2, top_k=1, **{**FAST, "lr": 5e-2, "warmup_ratio": 0.0, "trainable": trainable})
    run(store, "stage_c", cfg, {**BASE, "backbone": ("backbone", "b0"), "retrieve": ("retrieve", "r0")}, f"c_{preset}")
    out = store / "stage_c" / f"c_{preset}"
    base_dir = store / "backbone" / "b0" / "model"
    kw = dict(local_files_only=True, dtype=torch.float32)
    shipped = Qwen2VLForConditionalGeneration.from_pretrained(str(out / "model"), **kw).state_dict()
    base = Qwen2VLForConditionalGeneration.from_pretrained(str(base_dir), **kw)
    before = {k: v.clone() for k, v in base.state_dict().items()}
    rebuilt = PeftModel.from_pretrained(base, str(out / "adapter")).merge_and_unload().state_dict()
    assert set(rebuilt) == set(shipped)
    worst = max(float((rebuilt[k] - shipped[k]).abs().max()) for k in shipped)
    assert worst < 1e-5, worst
    head = "lm_head.weight"
    moved = float((shipped[head] - before[head]).abs().max())
    assert (moved > 1e-3) == (preset == "head_full")  # the head trained, or stayed frozen (LoRA only)
    assert max(float((shipped[k] - before[k]).abs().max()) for k in shipped if "layers.0.self_attn.q_proj" in k) > 0


def test_a_disk_without_room_for_the_merged_model_stops_the_stage_before_training(store, monkeypatch):
    """The stage knows what it will write once the model is loaded (its weights, ~3 MB for the tiny one):
    a disk with less free than that (plus the margin) stops it before the first step (issue 36.5)."""
    import collections

    from kept_lib.engine import store_errors

    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(store_errors.shutil, "disk_usage",
                        lambda p: usage(10**12, 0, store_errors.FULL_DISK_FREE_BYTES + 2**20))  # 1 MiB to spare
    monkeypatch.setattr(recipe, "train_lora", lambda *a, **kw: pytest.fail("trained on a full disk"))
    with pytest.raises(store_errors.StoreError, match=r"is full: .* stage 'stage_b''s adapter and merged model needs [1-9]"):
        run(store, "stage_b", StageBConfig(max_samples=2, **FAST), {**BASE, "backbone": ("backbone", "b0")}, "full")

"""Device check (issue 19): the rehearsal's predict and Stage C on a GPU, on a stand-in Qwen2-VL-2B checkpoint.

One prepared script, under 5 minutes on one H100 / A100 (nothing is downloaded):

    .venv/bin/python bench/gpu_qwen2vl_2b_latency.py                        # cuda, bf16, full 2B stand-in, 504x280
    .venv/bin/python bench/gpu_qwen2vl_2b_latency.py --preset qwen2.5-vl-3b-instruct
    .venv/bin/python bench/gpu_qwen2vl_2b_latency.py --tiny --device cpu    # CPU dry run: 2 layers, 56x56, few samples

What runs is KEPT's own code on a checkpoint folder with the published layout (tests.support.vlm_standin: real
config, 151k-token tokenizer with the real special ids, sharded bf16 safetensors, random weights):

1. ``load_vlm`` (Auto classes, ``local_files_only``) of the written folder;
2. predict: ``Predictor`` (the predict stage's class) with K = 2 exemplars per query (21 frames at the
   paper's 504x280 -> 180 visual tokens each), constrained decoding, greedy, static KV cache, the exemplar
   pixel/vision-feature caches; at batch 1 and at each batch size of ``--batch-sizes``; s/sample = wall
   seconds of ``predict`` over the queries (after one warm-up batch), the best batch reported;
3. Stage C: ``apply_trainable`` with the paper's policy (LoRA r 8 / alpha 16 on the LM linear layers, vision
   tower and projector frozen), ``build_stage_c_samples`` + ``SFTEncoder`` (K = 2) and ``train_lora`` with
   gradient checkpointing; s/step over ``--train-steps`` optimizer steps after one warm-up step
   (per-device batch 1, grad_accum 1: one 21-frame sample per step; the paper's recipe is 1 x 8).

With random weights the constrained decoder still writes a full contract instance; its length is set by
the grammar and the budget, so it is close to a trained model's. The paper: 7.36 s/sample on an A800;
our goal: under 1 s/sample batched. JSON to --out.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def make_clips(root: Path, n: int, w: int, h: int, seed: int):
    """``n`` clip rows (docs/contracts.md fields the prompt reads) whose 7 front frames are noise PNGs
    under ``root``; their futures are a smooth drive. Returns a DataFrame."""
    import pandas as pd
    from PIL import Image

    rng = np.random.RandomState(seed)
    rows = []
    for i in range(n):
        paths = []
        for j in range(7):
            rel = f"samples/CAM_FRONT/c{i:03d}_{j}.png"
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(rng.randint(0, 255, (h, w, 3), dtype=np.uint8)).save(root / rel)
            paths.append(rel)
        v = float(rng.uniform(3, 12))
        t = np.arange(-6, 1) * 0.5
        rows.append({
            "clip_id": f"scene-{i:04d}/0", "scene_name": f"scene-{i:04d}", "front_paths": paths,
            "hist_x": (v * t).tolist(), "hist_y": (0.1 * t).tolist(), "hist_speed": [v] * 7,
            "speed_mps": v, "accel_forward": 0.2, "accel_left": -0.1, "yaw_rate": 0.01,
            "nav_command": "go straight", "nav_x": 30.0, "nav_y": 0.5,
            "fut_x": (v * np.arange(1, 7) * 0.5).tolist(), "fut_y": rng.normal(0, 0.3, 6).cumsum().tolist(),
            "fut_speed": [v] * 6,
        })
    return pd.DataFrame(rows)


def sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    ap.add_argument("--tiny", action="store_true", help="2 layers, 56x56 frames, few samples (a CPU dry run)")
    ap.add_argument("--preset", default="qwen2-vl-2b-instruct")
    ap.add_argument("--layers", type=int, default=None, help="decoder layers (default: published; --tiny: 2)")
    ap.add_argument("--standin", type=Path, default=None, help="reuse this stand-in folder (else one is written)")
    ap.add_argument("--image-size", default="504x280", help="WxH of every frame (multiples of 28)")
    ap.add_argument("--batch-sizes", default="4,8,16", help="predict batch sizes to try after batch 1")
    ap.add_argument("--queries", type=int, default=16, help="queries per batched measurement")
    ap.add_argument("--queries-b1", type=int, default=4, help="queries at batch 1")
    ap.add_argument("--train-steps", type=int, default=3)
    ap.add_argument("--max-new-tokens", type=int, default=256)
    ap.add_argument("--budget-s", type=float, default=270.0, help="skip larger batches once this much time is used")
    ap.add_argument("--out", type=Path, default=Path("bench/out/gpu_qwen2vl_2b_latency.json"))
    args = ap.parse_args()
    t_start = time.perf_counter()

    import torch

    from kept_lib.finetune.config import StageCConfig
    from kept_lib.finetune.encoding import EncodedSFTDataset, SFTEncoder
    from kept_lib.finetune.lora import apply_trainable, count_parameters, expected_trainable_names, trainable_parameter_names
    from kept_lib.finetune.samples import build_stage_c_samples
    from kept_lib.finetune.train import train_lora
    from kept_lib.vlm.backbone import load_vlm
    from kept_lib.vlm.config import PredictConfig, VLMConfig
    from kept_lib.vlm.predict import Predictor
    from tests.support.vlm_standin import write_standin_checkpoint

    if args.device == "cuda" and not torch.cuda.is_available():
        print("kept: --device cuda but torch.cuda.is_available() is False (use --tiny --device cpu for a dry run)",
              file=sys.stderr)
        return 2
    device = torch.device(args.device)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    w, h = (int(v) for v in args.image_size.lower().split("x"))
    layers = args.layers
    if args.tiny:
        w, h, layers = 56, 56, layers or 2
        args.queries, args.queries_b1, args.train_steps, args.batch_sizes = 2, 1, 1, "2"
        torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    work = Path(tempfile.mkdtemp(prefix="kept-gpu-check-"))
    result: dict = {"command": "python " + " ".join(sys.argv), "torch": torch.__version__, "dtype": str(dtype),
                    "image_size": [w, h], "k": 2, "frames_per_prompt": 21,
                    "device": torch.cuda.get_device_name(0) if device.type == "cuda" else f"cpu ({platform.machine()})"}

    # ---- 1. the stand-in checkpoint and its load through the Auto classes
    t0 = time.perf_counter()
    model_dir = args.standin
    if model_dir is None:
        model_dir = work / args.preset
        result["standin"] = write_standin_checkpoint(model_dir, args.preset, layers=layers, init_device=args.device)
    result["standin_write_s"] = round(time.perf_counter() - t0, 1)
    t0 = time.perf_counter()
    model, processor = load_vlm(model_dir, device=device, dtype=dtype)
    sync(device)
    result["load_s"] = round(time.perf_counter() - t0, 1)
    result["parameters"] = sum(p.numel() for p in model.parameters())
    print(json.dumps({k: result[k] for k in ("device", "parameters", "standin_write_s", "load_s")}), flush=True)

    dataroot = work / "data"
    n_clips = max(args.queries, args.queries_b1) + 8
    clips = make_clips(dataroot, n_clips, w, h, seed=0)
    queries, kb = clips.iloc[:-8].to_dict("records"), clips.iloc[-8:].to_dict("records")
    exemplars = [[kb[i % 8], kb[(i + 1) % 8]] for i in range(len(queries))]
    vlm = VLMConfig(model=str(model_dir), image_width=w, image_height=h, input_protocol="paper_ego")

    # ---- 2. predict at batch 1 and batched
    def measure(batch: int, n: int) -> dict:
        cfg = PredictConfig(top_k=2, batch_size=batch, max_new_tokens=args.max_new_tokens)
        pred = Predictor(model, processor, vlm, cfg, dataroot)
        pred.predict(queries[:batch], exemplars[:batch])  # warm-up: kernels, caches of these exemplars
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        sync(device)
        t = time.perf_counter()
        rows = pred.predict(queries[:n], exemplars[:n])
        sync(device)
        wall = time.perf_counter() - t
        out = {"batch": batch, "queries": n, "s_per_sample": round(wall / n, 3), "wall_s": round(wall, 2),
               "parsed": sum(r.parsed for r in rows), "prompt_tokens_mean": float(np.mean([r.prompt_tokens for r in rows])),
               "generated_tokens_mean": float(np.mean([r.generated_tokens for r in rows]))}
        if device.type == "cuda":
            out["max_memory_gib"] = round(torch.cuda.max_memory_allocated() / 2**30, 2)
        print("predict", json.dumps(out), flush=True)
        return out

    runs = [measure(1, args.queries_b1)]
    for b in (int(v) for v in args.batch_sizes.split(",") if v.strip()):
        if time.perf_counter() - t_start > args.budget_s * 0.6:
            print(f"skipping batch {b}: {time.perf_counter() - t_start:.0f} s used of the {args.budget_s:.0f} s budget")
            break
        try:
            runs.append(measure(b, max(b, args.queries)))
        except torch.OutOfMemoryError as e:  # the best batch is the largest that fits
            print(f"batch {b}: out of memory ({e})", flush=True)
            torch.cuda.empty_cache()
            break
    result["predict"] = runs
    best = min(runs, key=lambda r: r["s_per_sample"])
    result["predict_s_per_sample_batch1"] = runs[0]["s_per_sample"]
    result["predict_best"] = {"batch": best["batch"], "s_per_sample": best["s_per_sample"]}
    del model
    if device.type == "cuda":
        torch.cuda.empty_cache()

    # ---- 3. Stage C LoRA steps (the paper's policy, K = 2, gradient checkpointing)
    import pandas as pd

    train_clips = clips.iloc[: args.train_steps + 1]
    retrieval = pd.DataFrame({"clip_id": train_clips["clip_id"],
                              "neighbor_ids": [[kb[i % 8]["clip_id"], kb[(i + 1) % 8]["clip_id"]]
                                               for i in range(len(train_clips))]})
    samples = build_stage_c_samples(train_clips, retrieval, clips.iloc[-8:], top_k=2, include_ego_status=True)
    model, processor = load_vlm(model_dir, device="cpu", dtype=dtype, for_training=True)
    cfg = StageCConfig(per_device_batch_size=1, grad_accum=1, checkpoint_every_steps=0, gradient_checkpointing=True,
                       warmup_ratio=0.0, val_limit=0)
    expected = expected_trainable_names(model, cfg)
    model = apply_trainable(model, cfg)
    result["trainable_ok"] = trainable_parameter_names(model) == expected
    result["trainable_parameters"] = count_parameters(model)["trainable"]
    enc = SFTEncoder(processor, dataroot, (w, h))
    timings = []
    for phase, steps in (("warm-up", 1), ("timed", args.train_steps)):  # a fresh checkpoint folder each: no resume
        data = EncodedSFTDataset(samples[:steps], enc)
        step_cfg = cfg.model_copy(update={"max_steps": steps, "epochs": 1.0})
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        res = train_lora(model, data, None, step_cfg, pad_token_id=enc.pad_id, checkpoint_dir=work / f"ck-{phase}",
                         device=device, dtype=dtype)
        sync(device)
        timings.append({"phase": phase, "steps": res.steps_done, "resumed_from": res.resumed_from_step,
                        "wall_s": round(res.wall_s, 2),
                        "s_per_step": round(res.wall_s / max(res.steps_done, 1), 3),
                        "tokens_per_sample": float(np.mean([int(enc.encode(s)["input_ids"].numel()) for s in samples[:1]]))})
        if device.type == "cuda":
            timings[-1]["max_memory_gib"] = round(torch.cuda.max_memory_allocated() / 2**30, 2)
        print("stage_c", json.dumps(timings[-1]), flush=True)
    result["stage_c"] = timings
    result["stage_c_s_per_step"] = timings[-1]["s_per_step"]
    result["wall_s"] = round(time.perf_counter() - t_start, 1)
    result["paper_s_per_sample"] = 7.36
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in ("device", "predict_s_per_sample_batch1", "predict_best",
                                             "stage_c_s_per_step", "trainable_ok", "wall_s")}))
    return 0 if result["trainable_ok"] else 1


if __name__ == "__main__":
    sys.exit(main())

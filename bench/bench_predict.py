"""Benchmark the predict path on the tiny backbone: batched + cached against naive one-at-a-time.

How to run (from the repository root):

    .venv/bin/python bench/bench_predict.py                       # 64 queries, K=2, batch 16, 1 thread
    .venv/bin/python bench/bench_predict.py --queries 200 --naive-queries 24 --threads 2

What it does: builds the tiny backbone (``VLMConfig()`` defaults) in a temporary folder, writes a small
synthetic clip set in the clips schema (scenes of ``--frames`` keyframes cut into stride-1 clips, like
the real test subset, with 192x108 PNG frames like the synthetic world's cameras) and a kb whose clips are
random neighbours of each query, then times two paths over the same queries, in the same process,
greedy and constrained:

- fast (the predict stage's defaults): ``Predictor`` with ``cache_exemplar_pixels=True`` (decoded-image,
  pixel_values and vision-tower-output caches), a static KV cache and ``--batch`` queries per generate() call;
- naive: a fresh ``Predictor`` with no caches, transformers' default dynamic KV cache and batch 1, on the
  first ``--naive-queries`` queries (it is slow), so each query decodes and processes all its 7 + 7K
  frames again.

Both paths get one untimed warm-up batch, and they alternate ``--rounds`` times so that a shared
machine's load hits both alike; the round with the median speed-up is reported. Reported: samples/s of each, the speed-up, generated tokens/s,
mean prompt / generated tokens, parse rate, cache hit rates, and how many of the common queries gave the
same text (left padding in a batch can change greedy ties). Markdown on stdout, JSON to --out.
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

from kept_lib.engine.parallel import torch_threads  # noqa: E402
from kept_lib.vlm.backbone import load_vlm  # noqa: E402
from kept_lib.vlm.config import PredictConfig, VLMConfig  # noqa: E402
from kept_lib.vlm.predict import Predictor  # noqa: E402
from kept_lib.vlm.tiny_vlm import build_tiny_vlm  # noqa: E402


def make_clips(dataroot: Path, subset: str, n_scenes: int, frames: int, seed: int, px=(192, 108)) -> list[dict]:
    """Stride-1 clips of ``n_scenes`` scenes with ``frames`` keyframes each (7 past incl. t0, 6 future)."""
    from PIL import Image

    rng = np.random.RandomState(seed)
    rows = []
    for s in range(n_scenes):
        scene = f"{subset}-{s:03d}"
        paths = []
        for f in range(frames):
            rel = f"samples/CAM_FRONT/{scene}_{f:03d}.png"
            (dataroot / rel).parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(rng.randint(0, 255, (px[1], px[0], 3), dtype=np.uint8)).save(dataroot / rel)
            paths.append(rel)
        v = float(rng.uniform(2, 12))
        for t0 in range(6, frames - 6):
            th, tf = np.arange(-6, 1) * 0.5, np.arange(1, 7) * 0.5
            rows.append(
                dict(
                    clip_id=f"{scene}/{t0}", front_paths=paths[t0 - 6 : t0 + 1], hist_x=(v * th).tolist(),
                    hist_y=(0.1 * th).tolist(), hist_speed=[v] * 7, fut_x=(v * tf).tolist(), fut_y=(0.05 * tf**2).tolist(),
                    fut_speed=[v] * 6, speed_mps=v, accel_forward=0.1, accel_left=0.0, yaw_rate=0.01,
                    nav_command="straight", nav_x=30.0, nav_y=0.5,
                )
            )
    return rows


def run_path(model, processor, vlm, cfg, dataroot, queries, exemplars) -> dict:
    warm = Predictor(model, processor, vlm, cfg, dataroot)
    warm.predict(queries[: cfg.batch_size], exemplars[: cfg.batch_size])  # untimed warm-up (allocator, kernels)
    p = Predictor(model, processor, vlm, cfg, dataroot)
    t0 = time.perf_counter()
    rows = p.predict(queries, exemplars)
    wall = time.perf_counter() - t0
    gen = sum(r.generated_tokens for r in rows)
    out = {
        "n": len(rows),
        "wall_s": round(wall, 3),
        "samples_per_s": round(len(rows) / wall, 3),
        "generated_tokens_per_s": round(gen / p.gen_time_s, 1),
        "generate_share": round(p.gen_time_s / wall, 3),
        "prompt_tokens_mean": float(np.mean([r.prompt_tokens for r in rows])),
        "generated_tokens_mean": float(np.mean([r.generated_tokens for r in rows])),
        "parse_rate": float(np.mean([r.parsed for r in rows])),
    }
    if p.pixel_cache is not None:
        pc, ic = p.pixel_cache, p.image_cache
        out["pixel_cache_hit_rate"] = round(pc.hits / max(pc.hits + pc.misses, 1), 3)
        out["image_cache_hit_rate"] = round(ic.hits / max(ic.hits + ic.misses, 1), 3)
        fc = p.feature_cache
        out["vision_feature_cache_hit_rate"] = round(fc.hits / max(fc.hits + fc.misses, 1), 3)
    out["texts"] = [r.raw_text for r in rows]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--queries", type=int, default=64, help="query clips for the fast path")
    ap.add_argument("--naive-queries", type=int, default=16, help="first N queries also run through the naive path")
    ap.add_argument("--k", type=int, default=2, help="exemplars per query")
    ap.add_argument("--batch", type=int, default=16, help="fast-path batch size")
    ap.add_argument("--kb-scenes", type=int, default=3, help="kb scenes (x (frames-12) clips each)")
    ap.add_argument("--frames", type=int, default=40, help="keyframes per synthetic scene (20 s at 2 Hz)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--rounds", type=int, default=3, help="alternate fast and naive this many times (shared machines: same load for both); medians reported")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("bench/out/bench_predict.json"))
    args = ap.parse_args()

    import torch

    vlm = VLMConfig()
    tmp = Path(tempfile.mkdtemp(prefix="bench_predict_"))
    dataroot = tmp / "data"
    per_scene = args.frames - 12
    queries = make_clips(dataroot, "test", -(-args.queries // per_scene), args.frames, args.seed)[: args.queries]
    kb = make_clips(dataroot, "kb", args.kb_scenes, args.frames, args.seed + 1)
    rng = np.random.RandomState(args.seed)
    exemplars = [[kb[j] for j in rng.choice(len(kb), args.k, replace=False)] for _ in queries]

    with torch_threads(args.threads):
        model_dir = build_tiny_vlm(tmp / "model", vlm)
        model, processor = load_vlm(model_dir, device="cpu", dtype=torch.float32)
        fast_cfg = PredictConfig(top_k=args.k, batch_size=args.batch, cache_exemplar_pixels=True, kv_cache="static")
        naive_cfg = PredictConfig(top_k=args.k, batch_size=1, cache_exemplar_pixels=False, kv_cache="dynamic")
        n = min(args.naive_queries, len(queries))
        rounds = []
        for _ in range(args.rounds):
            fast = run_path(model, processor, vlm, fast_cfg, dataroot, queries, exemplars)
            naive = run_path(model, processor, vlm, naive_cfg, dataroot, queries[:n], exemplars[:n])
            rounds.append((fast, naive, fast["samples_per_s"] / naive["samples_per_s"]))
    rounds.sort(key=lambda r: r[2])
    fast, naive, speedup = rounds[len(rounds) // 2]  # the round with the median speed-up
    same = sum(a == b for a, b in zip(fast["texts"][:n], naive["texts"]))
    for f, nv, _ in rounds:
        f.pop("texts", None), nv.pop("texts", None)
    result = {
        "command": "python " + " ".join(sys.argv),
        "machine": f"{platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores, torch {torch.__version__}, threads {args.threads}",
        "k": args.k, "batch": args.batch, "kb_clips": len(kb), "image_size": list(vlm.image_size),
        "fast": fast, "naive": naive,
        "speedup": round(speedup, 2),
        "speedup_per_round": [round(r[2], 2) for r in rounds],
        "same_text_on_common_queries": f"{same}/{n}",
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"| path | n | samples/s | gen tokens/s | prompt tok | gen tok | parse rate |\n|---|---|---|---|---|---|---|")
    for name, r in (("batched+cached", fast), ("naive 1-at-a-time", naive)):
        print(f"| {name} | {r['n']} | {r['samples_per_s']} | {r['generated_tokens_per_s']} | {r['prompt_tokens_mean']:.0f} | {r['generated_tokens_mean']:.1f} | {r['parse_rate']:.2f} |")
    print(f"\nspeed-up {result['speedup']}x (median round; all rounds {result['speedup_per_round']}); same text on common queries {result['same_text_on_common_queries']}; {result['machine']}")


if __name__ == "__main__":
    main()

"""Benchmark the TFSF fusion paths: fast (per-stage 1x1 conv, then upsample+sum) vs literal (upsample, concat, conv).

Paper-size encoder (Swin-T layout, random init, 224 x 224, 7 frames, C' = 64) on CPU. Each path runs in its
own subprocess so that its peak resident memory (``resource.getrusage(...).ru_maxrss``) is its own; the
reported "activation peak" is that peak minus the RSS after the model is built and one warm-up clip has run
at the smallest size (weights, allocator pools and libraries are in both).

Run:
    .venv/bin/python bench/bench_encoder.py                  # inference (embedding), batch 1 clip, 3 timed iters
    .venv/bin/python bench/bench_encoder.py --mode train --batch 2   # forward + backward (BatchNorm needs >= 2 clips)
    .venv/bin/python bench/bench_encoder.py --iters 5 --batch 2 --threads 2
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _rss_mb() -> float:
    """Current resident set size in MiB (Linux /proc)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def worker(path: str, mode: str, iters: int, batch: int, threads: int) -> dict:
    import torch

    sys.path.insert(0, str(ROOT))
    from kept_lib.video_encoder.model import tfsf_encoder_swin_tiny

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = tfsf_encoder_swin_tiny(fast_fusion=(path == "fast"), temporal_dropout=0.0)
    model.train(mode == "train")
    x = torch.randn(batch, 7, 3, 224, 224)  # (B, T, 3, H, W)

    def step():
        if mode == "train":
            model.zero_grad(set_to_none=True)
            model(x).sum().backward()
        else:
            with torch.inference_mode():
                model(x)

    base_rss = _rss_mb()
    step()  # warm-up (allocations of the first iteration count towards the peak, as they are the same each time)
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB -> MiB on Linux
    return {"path": path, "mode": mode, "batch": batch, "threads": threads, "iters": iters,
            "sec_per_clip": min(times) / batch, "mean_sec_per_clip": sum(times) / len(times) / batch,
            "clips_per_s": batch / min(times), "peak_rss_mb": peak, "base_rss_mb": base_rss,
            "activation_peak_mb": peak - base_rss}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=["infer", "train"], default="infer")
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--batch", type=int, default=1, help="clips per forward (>= 2 with --mode train)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--worker", choices=["fast", "literal"], help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.mode == "train" and args.batch < 2:
        # the projection head's BatchNorm cannot normalise a single clip in training mode
        raise SystemExit("--mode train needs --batch 2 or more")
    if args.worker:
        print(json.dumps(worker(args.worker, args.mode, args.iters, args.batch, args.threads)))
        return
    results = {}
    for path in ("fast", "literal"):
        cmd = [sys.executable, __file__, "--worker", path, "--mode", args.mode, "--iters", str(args.iters),
               "--batch", str(args.batch), "--threads", str(args.threads)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise SystemExit(f"the {path} worker failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}")
        results[path] = json.loads(proc.stdout.strip().splitlines()[-1])
    print(f"TFSF Swin-T 224x224x7, mode={args.mode}, batch={args.batch}, threads={args.threads}, "
          f"best of {args.iters} (after 1 warm-up)")
    print(f"{'path':8s} {'clips/s':>9s} {'s/clip':>8s} {'peak RSS MiB':>13s} {'activation MiB':>15s}")
    for r in results.values():
        print(f"{r['path']:8s} {r['clips_per_s']:9.3f} {r['sec_per_clip']:8.2f} {r['peak_rss_mb']:13.0f} "
              f"{r['activation_peak_mb']:15.0f}")
    f, lit = results["fast"], results["literal"]
    print(f"speed-up fast/literal: {f['clips_per_s'] / lit['clips_per_s']:.2f}x; activation memory fast/literal: "
          f"{f['activation_peak_mb'] / max(lit['activation_peak_mb'], 1e-9):.3f}; "
          f"peak RSS fast/literal: {f['peak_rss_mb'] / lit['peak_rss_mb']:.3f}")
    print(json.dumps(results))


if __name__ == "__main__":
    main()

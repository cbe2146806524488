"""Per-core throughput of the frame loaders on real-size 1600x900 JPEGs, and the caches' memory at paper scale.

    nice -n 10 .venv/bin/python bench/bench_loaders.py            # prints one JSON line, writes bench/out/loaders.json
    nice -n 10 .venv/bin/python bench/bench_loaders.py --frames 48 --repeats 3

What it does (docs/data-path.md has the table and the workers-per-H100 arithmetic made from it):

1. Writes ``--frames`` CAM JPEGs at nuScenes' 1600x900 into a temporary folder: the synthetic world's renderer
   (``kept_lib.synthetic``, one dry daytime scene, six cameras) at 1600x900, then sensor-like noise (per-pixel
   Gaussian noise and a fixed-pattern grain, as a real camera's sensor adds: the renderer's flat shading alone
   compresses to ~65-85 KB), saved at JPEG quality 90 (lower only if a file would pass ``MAX_KB``), so the files
   have a real camera frame's size (nuScenes CAM keyframes: ~100-250 KB); their sizes are reported.
2. On ONE thread (``torch.set_num_threads(1)``, one process: "per core") times in CPU seconds, over every file,
   ``--repeats`` passes after a warm-up pass: the encoder's ``load_frame`` to 224x224 and to the augmentation's load size
   336x336 (224 x ``load_scale`` 1.5), with JPEG draft decoding (what the library does) and without (full decode
   then resize); the VLM's ``load_image`` to 504x280 with and without draft; the Qwen2-VL image processor
   (the published preprocessor config, the class ``load_vlm``'s processor uses) on one 504x280 image; one
   augmented view of a 7-frame clip (``apply_view``, 336x336 -> 224x224, the paper's augmentation draws).
3. Computes (allocates nothing) the memory of each cache at paper scale: unbounded (every distinct entry the
   stage touches), under the old item-count bounds, and under the byte bounds (``run.cache_mib`` defaults and
   configs/nuscenes.yaml's).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

MIB = 2**20
ENC_SIZES = {"224x224": (224, 224), "336x336": (336, 336)}  # (H, W): the encoder's size and its load size
NOISE_SIGMA, GRAIN_SIGMA = 2.0, 1.5  # grey levels: per-pixel noise, fixed pattern (a sensor's)
MAX_KB = 240  # each file is saved at the highest JPEG quality (90, 85, ...) that keeps it under this size
VLM_SIZE = (504, 280)  # (W, H): the paper's VLM frame (180 visual tokens)
#: nuScenes v1.0-trainval: keyframes (CAM_FRONT samples) and scenes; the paper's split sizes (clips).
TRAINVAL_KEYFRAMES, TRAINVAL_SCENES, SPLIT_CLIPS, PREDICT_CLIPS, VAL_SCENES = 34_149, 850, 10_000, 6_019, 150


# ------------------------------------------------------------------------------------------- the files


def write_frames(out: Path, n: int, quality: int = 90, seed: int = 0, noise: float = NOISE_SIGMA,
                 grain: float = GRAIN_SIGMA) -> tuple[list[Path], list[int], list[int]]:
    """``n`` 1600x900 camera JPEGs: the synthetic renderer's frames plus sensor-like noise (see the docstring)."""
    import numpy as np
    from PIL import Image

    from kept_lib.synthetic.config import SyntheticWorldConfig
    from kept_lib.synthetic.world import generate_world

    cams = 6
    keyframes = max(2, -(-n // cams))
    world = out / "world"
    generate_world(SyntheticWorldConfig(n_scenes=1, n_val_scenes=0, scene_keyframes=keyframes, image_width=1600,
                                        image_height=900, jpeg_quality=quality, rain_fraction=0.0, night_fraction=0.0,
                                        dusk_glare_fraction=0.0, lidar_rings=1, lidar_azimuth_steps=8),
                   world)
    rendered = sorted((world / "samples").glob("CAM_*/*.jpg"))[:n]
    rng = np.random.default_rng(seed)
    pattern = rng.normal(0.0, grain, (900, 1600, 1)).astype(np.float32)  # fixed-pattern noise of the "sensor"
    paths, qualities = [], []
    for i, src in enumerate(rendered):
        with Image.open(src) as im:
            x = np.asarray(im.convert("RGB"), dtype=np.float32)
        x = x + pattern + rng.normal(0.0, noise, x.shape).astype(np.float32)  # shot / read noise per pixel
        p = out / f"frame_{i:03d}.jpg"
        img = Image.fromarray(np.clip(x, 0, 255).astype(np.uint8))
        for q in range(quality, 40, -5):  # the highest quality whose file is no larger than a real CAM frame's
            img.save(p, quality=q)
            if p.stat().st_size <= MAX_KB * 1000:
                break
        paths.append(p)
        qualities.append(q)
    return paths, [p.stat().st_size for p in rendered], qualities


# -------------------------------------------------------------------------------------- the loaders


def load_frame_no_draft(path: Path, size: tuple[int, int]):
    """``kept_lib.video_encoder.data.load_frame`` without ``draft``: full decode, then the same resize."""
    import numpy as np
    import torch
    from PIL import Image

    with Image.open(path) as im:
        arr = np.asarray(im.convert("RGB").resize((size[1], size[0]), Image.BILINEAR), dtype=np.uint8)
    return torch.from_numpy(arr.copy()).permute(2, 0, 1)


def load_image_no_draft(path: Path, size: tuple[int, int]):
    """``kept_lib.vlm.images.load_image`` without ``draft``."""
    from PIL import Image

    with Image.open(path) as im:
        img = im.convert("RGB")
    return img.resize(tuple(size), Image.BILINEAR) if img.size != tuple(size) else img


def per_s(fn, items, repeats: int) -> float:
    """Calls per CPU second of ``fn`` over ``items``: the median of ``repeats`` timed passes after one warm-up.

    CPU time, not wall time: on a machine shared with other jobs the wall clock counts their turns too, while a
    single-threaded process's CPU seconds are the core-seconds a loader worker needs."""
    for it in items:
        fn(it)
    rates = []
    for _ in range(repeats):
        t0 = time.process_time()  # this process's CPU seconds (one thread): a core's work, even on a shared machine
        for it in items:
            fn(it)
        rates.append(len(items) / (time.process_time() - t0))
    return round(statistics.median(rates), 1)


def measure(paths: list[Path], repeats: int) -> dict:
    import numpy as np
    import torch
    from transformers import AutoImageProcessor

    from kept_lib.video_encoder.config import AugmentConfig
    from kept_lib.video_encoder.data import apply_view, load_frame, sample_view_params
    from kept_lib.vlm.images import load_image
    from tests.support.vlm_standin import PUBLISHED_PREPROCESSOR

    rates: dict[str, float] = {}
    for name, size in ENC_SIZES.items():
        rates[f"encoder_load_frame_{name}_draft"] = per_s(lambda p: load_frame(p, size), paths, repeats)
        rates[f"encoder_load_frame_{name}_no_draft"] = per_s(lambda p: load_frame_no_draft(p, size), paths, repeats)
    rates["vlm_load_image_504x280_draft"] = per_s(lambda p: load_image(p, VLM_SIZE), paths, repeats)
    rates["vlm_load_image_504x280_no_draft"] = per_s(lambda p: load_image_no_draft(p, VLM_SIZE), paths, repeats)

    with tempfile.TemporaryDirectory() as d:  # the published preprocessor_config.json, loaded as load_vlm loads it
        (Path(d) / "preprocessor_config.json").write_text(json.dumps(
            {**PUBLISHED_PREPROCESSOR, "image_processor_type": "Qwen2VLImageProcessor"}))
        proc = AutoImageProcessor.from_pretrained(d)
    images = [load_image(p, VLM_SIZE) for p in paths]
    rates["qwen2vl_image_processor_504x280"] = per_s(lambda im: proc(images=[im], return_tensors="pt"), images, repeats)
    feats = proc(images=[images[0]], return_tensors="pt")
    pixel_entry = int(feats["pixel_values"].numel() * feats["pixel_values"].element_size())

    clip = torch.stack([load_frame(p, ENC_SIZES["336x336"]) for p in paths[:7]])  # (7, 3, 336, 336) uint8
    aug = AugmentConfig()
    params = [sample_view_params(np.random.default_rng([0, i]), (336, 336), aug) for i in range(len(paths))]
    rates["encoder_apply_view_7x336_to_224_views"] = per_s(lambda v: apply_view(clip, v, (224, 224)), params[:16],
                                                           repeats)
    return {"rates_per_s": rates, "image_processor_class": type(proc).__name__,
            "pixel_values_shape_504x280": list(feats["pixel_values"].shape), "pixel_entry_bytes": pixel_entry}


# ------------------------------------------------------------------------------------ cache memory


def cache_memory(pixel_entry: int, nuscenes_mib: dict[str, int]) -> dict:
    """Bytes of each cache at paper scale (computed): unbounded, old count bounds, byte bounds."""
    from kept_lib.engine.run_config import CacheBudget

    per_scene = TRAINVAL_KEYFRAMES / TRAINVAL_SCENES  # 40.2 keyframes
    clips_per_scene = per_scene - 12  # a clip needs 6 keyframes before and 6 after its t0
    split_frames = round(SPLIT_CLIPS / clips_per_scene * per_scene)  # CAM_FRONT keyframes of a 10k-clip split
    entry = {"frames": 336 * 336 * 3, "images": VLM_SIZE[0] * VLM_SIZE[1] * 3, "pixels": pixel_entry,
             "features_2b": 180 * 1536 * 2, "features_7b": 180 * 3584 * 2}  # bf16 merged tokens, hidden 1536 / 3584
    distinct = {
        "encoder": split_frames,  # the encoder split's CAM_FRONT keyframes (train + val)
        "stage_c": 2 * split_frames,  # finetune clips' frames + their exemplars' (kb clips') frames
        "predict": min(PREDICT_CLIPS + 6 * VAL_SCENES, PREDICT_CLIPS * 7) + split_frames,  # queries + kb exemplars
    }
    default, paper = CacheBudget().model_dump(), dict(CacheBudget().model_dump(), **nuscenes_mib)
    old_count = {("encoder", "frames"): None, ("stage_c", "images"): 2048, ("stage_c", "pixels"): 2048,
                 ("predict", "images"): 4096, ("predict", "pixels"): 8192, ("predict", "features_2b"): 8192,
                 ("predict", "features_7b"): 8192}
    out = {"entry_bytes": entry, "distinct_entries": distinct, "caches": {}}
    for (stage, cache), count in old_count.items():
        budget = cache.split("_")[0]
        unbounded = distinct[stage] * entry[cache]
        out["caches"][f"{stage}.{cache}"] = {
            "unbounded_gib": round(unbounded / 2**30, 2),
            "old_count_bound_gib": round(min(count, distinct[stage]) * entry[cache] / 2**30, 2) if count else None,
            "default_bound_gib": round(min(unbounded, default[budget] * MIB) / 2**30, 2),
            "nuscenes_bound_gib": round(min(unbounded, paper[budget] * MIB) / 2**30, 2),
            "nuscenes_entries_held": min(distinct[stage], paper[budget] * MIB // entry[cache]),
        }
    return out


#: One H100, Qwen2-VL-2B (docs/gpu-plan.md section 4, computed by bench/gpu_plan.py): hours per stage at the paper's
#: samples x epochs, and predict's s/sample at batch 16. The encoder's is computed here the same way: ~5 GMAC per
#: 224x224 frame (Swin-T 4.5 + the fusion's ~0.4; docs/encoder.md), x 2 FLOPs, x 3 for forward + backward,
#: 2 views x 7 frames per clip, at gpu_plan's TRAIN_MFU (30 %) of 989 TFLOP/s.
H100_2B = {"stage_a": (2.2, 100_000 * 5, 1), "stage_b": (2.3, 10_000 * 10, 6), "stage_c": (7.7, 10_000 * 10, 21)}
H100_PREDICT_S = 0.33
ENCODER_FLOP_PER_CLIP = 5e9 * 2 * 3 * 2 * 7
HEADROOM = 1.25


def workers_per_h100(rates: dict[str, float]) -> dict:
    """Cores of loader work one H100 keeps busy per stage, from the measured per-core rates (computed)."""
    import math

    frame_s = 1 / rates["vlm_load_image_504x280_draft"] + 1 / rates["qwen2vl_image_processor_504x280"]
    out: dict[str, dict] = {"vlm_frame_cpu_ms": round(1e3 * frame_s, 2)}
    for stage, (hours, samples, frames) in H100_2B.items():
        per_s = samples / (hours * 3600)
        cores = per_s * frames * frame_s
        out[stage] = {"gpu_samples_per_s": round(per_s, 2), "cores": round(cores, 2),
                      "workers": math.ceil(cores * HEADROOM)}
    cores = frame_s * 21 / H100_PREDICT_S  # every frame a miss: the upper bound
    out["predict"] = {"gpu_samples_per_s": round(1 / H100_PREDICT_S, 2), "cores_no_cache_hits": round(cores, 2),
                      "workers": math.ceil(cores * HEADROOM), "built": False}
    clip_s = 2 / rates["encoder_apply_view_7x336_to_224_views"] + 7 / rates["encoder_load_frame_336x336_draft"]
    gpu = 989e12 * 0.30 / ENCODER_FLOP_PER_CLIP
    out["encoder"] = {"clip_cpu_ms": round(1e3 * clip_s, 1), "gpu_clips_per_s": round(gpu), "cores": round(gpu * clip_s, 1),
                      "clips_per_s_with_14_workers": round(14 / clip_s, 1)}
    return out


def nuscenes_cache_mib() -> dict[str, int]:
    import yaml

    cfg = yaml.safe_load((REPO / "configs" / "nuscenes.yaml").read_text())
    return dict((cfg.get("run") or {}).get("cache_mib") or {})


def load_average() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    os.environ["OMP_NUM_THREADS"] = "1"
    started = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    load_before = load_average()
    with tempfile.TemporaryDirectory() as d:
        paths, rendered_sizes, qualities = write_frames(Path(d), args.frames)
        sizes = sorted(p.stat().st_size for p in paths)
        load_start = load_average()
        measured = measure(paths, args.repeats)
    load_after = load_average()
    result = {
        "started": started,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {platform.platform()}",
        "threads": torch.get_num_threads(),
        "load_average_1_5_15": {"before": load_before, "measuring_start": load_start, "after": load_after},
        "files": {"n": len(paths), "size": "1600x900", "jpeg_quality": f"<= 90, the highest under {MAX_KB} KB", "kb_min": round(sizes[0] / 1e3, 1),
                  "kb_median": round(statistics.median(sizes) / 1e3, 1), "kb_max": round(sizes[-1] / 1e3, 1),
                  "jpeg_quality_min_median_max": [min(qualities), statistics.median(qualities), max(qualities)],
                  "noise_sigma": NOISE_SIGMA, "grain_sigma": GRAIN_SIGMA,
                  "rendered_kb_median_no_noise": round(statistics.median(rendered_sizes) / 1e3, 1)},
        **measured,
        "cache_memory": cache_memory(measured["pixel_entry_bytes"], nuscenes_cache_mib()),
        "workers_per_h100": workers_per_h100(measured["rates_per_s"]),
    }
    print(json.dumps(result))
    print(f"load average before {load_before}, after {load_after}", file=sys.stderr)
    out = REPO / "bench" / "out" / "loaders.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

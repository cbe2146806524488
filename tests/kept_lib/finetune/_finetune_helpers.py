"""Shared test helpers for kept_lib.finetune: a tiny Qwen2-VL built from a config and a synthetic SFT set."""

from __future__ import annotations

import torch

from kept_lib.dataset.constants import SURROUND_CAMERAS

VOCAB = 96
IMAGE_TOKEN, VIDEO_TOKEN, VISION_START, VISION_END = 90, 91, 92, 93
PAD = 0


def tiny_qwen2vl(seed: int = 0):
    """A 2-layer Qwen2VLForConditionalGeneration with random (seeded) weights, ~60k parameters."""
    from transformers import Qwen2VLConfig, Qwen2VLForConditionalGeneration

    cfg = Qwen2VLConfig(
        text_config=dict(
            vocab_size=VOCAB, hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
            num_key_value_heads=1, max_position_embeddings=1024,
            rope_scaling={"type": "mrope", "mrope_section": [2, 3, 3]}, bos_token_id=1, eos_token_id=2,
            pad_token_id=PAD,
        ),
        vision_config=dict(depth=1, embed_dim=16, hidden_size=32, num_heads=2, mlp_ratio=2, patch_size=14,
                           spatial_merge_size=2, temporal_patch_size=2, in_channels=3),
        image_token_id=IMAGE_TOKEN, video_token_id=VIDEO_TOKEN, vision_start_token_id=VISION_START,
        vision_end_token_id=VISION_END,
    )
    torch.manual_seed(seed)
    model = Qwen2VLForConditionalGeneration(cfg)
    model.eval()
    return model


class ToySFT:
    """Seeded toy SFT samples: prompt tokens (+ one 4x4-patch image) then a 6-token answer that is a
    deterministic function of the prompt's first token, so a model can learn it."""

    def __init__(self, n: int, seed: int = 0, with_image: bool = True):
        g = torch.Generator().manual_seed(seed)
        self.items = []
        for i in range(n):
            k = int(torch.randint(3, 7, (1,), generator=g))
            prompt = [k] + torch.randint(3, 80, (int(torch.randint(4, 9, (1,), generator=g)),), generator=g).tolist()
            answer = [10, 11, 12] + [(k * (j + 2)) % 77 + 3 for j in range(3)] + [2]
            item = {}
            if with_image and i % 2 == 0:
                prompt = prompt + [VISION_START] + [IMAGE_TOKEN] * 4 + [VISION_END]
                item["pixel_values"] = torch.randn(16, 3 * 2 * 14 * 14, generator=g)
                item["image_grid_thw"] = torch.tensor([[1, 4, 4]])
            ids = torch.tensor(prompt + answer)
            labels = torch.tensor([-100] * len(prompt) + answer)
            item.update(input_ids=ids, labels=labels, mm_token_type_ids=(ids == IMAGE_TOKEN).long())
            self.items.append(item)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int):
        return self.items[i]


# ------------------------------------------------------------------------------ a miniature world on disk

def make_world(root, n_scenes: int = 4, clips_per_scene: int = 3, seed: int = 0, finetune_speeds=None):
    """Write small PNG frames under ``root`` and return clip tables in the docs/contracts.md schema.

    ``finetune_speeds`` (m/s, one per finetune clip, in order) replaces the seeded speeds of the finetune
    clips (the random stream is unchanged, so the other subsets stay the same).

    Returns:
        dict subset -> DataFrame for "finetune", "finetune_sft", "kb", "val", plus "vqa" (vqa_objects),
        "retrieve_finetune" and "retrieve_val" (neighbour ids into kb, never from the query's scene).
    """
    import numpy as np
    import pandas as pd
    from PIL import Image

    rng = np.random.RandomState(seed)
    subsets = {"finetune": [], "kb": [], "val": []}
    vqa = []
    scene_i = 0
    for subset in subsets:
        for _ in range(n_scenes):
            scene = f"scene-{scene_i:04d}"
            scene_i += 1
            for c in range(clips_per_scene):
                tok = f"{scene}-t{c}"
                speed = float(rng.uniform(2, 12))
                if finetune_speeds is not None and subset == "finetune":
                    speed = float(finetune_speeds[len(subsets["finetune"])])
                paths = []
                for f in range(7):
                    rel = f"samples/CAM_FRONT/{tok}_{f}.png"
                    paths.append(rel)
                surround = [f"samples/{cam}/{tok}.png" for cam in SURROUND_CAMERAS]
                for rel in paths + surround[1:]:
                    p = root / rel
                    p.parent.mkdir(parents=True, exist_ok=True)
                    arr = (rng.rand(36, 64, 3) * 60 + speed * 15).clip(0, 255).astype("uint8")
                    Image.fromarray(arr).save(p)
                t_hist = np.arange(-6, 1) * 0.5
                t_fut = np.arange(1, 7) * 0.5
                row = dict(
                    clip_id=f"{scene}/{tok}", subset=subset, scene_name=scene, scene_token=scene, sample_token=tok,
                    t0_timestamp=c * 500_000, front_paths=paths, surround_paths=[paths[-1]] + surround[1:],
                    hist_x=list(speed * t_hist), hist_y=[0.0] * 7, hist_speed=[speed] * 7,
                    fut_x=list(speed * t_fut), fut_y=list(0.1 * t_fut), fut_speed=[speed] * 6, fut_valid=[True] * 6,
                    speed_mps=speed, speed_kmh=speed * 3.6, accel_forward=0.0, accel_left=0.0, yaw_rate=0.0,
                    nav_command="go_straight", nav_x=speed * 4.0, nav_y=0.0,
                )
                subsets[subset].append(row)
                for j in range(2):
                    x0 = float(rng.uniform(0, 40))
                    vqa.append(dict(
                        clip_id=row["clip_id"], sample_token=tok, instance_token=f"inst-{tok}-{j}",
                        category=["vehicle.car", "human.pedestrian.adult"][j], width=1.9 - j, length=4.5 - 3.8 * j,
                        height=1.6 + 0.1 * j, distance=float(rng.uniform(5, 60)), box2d_x0=x0, box2d_y0=10.0,
                        box2d_x1=x0 + 20, box2d_y1=30.0, visibility=4,
                    ))
    tables = {k: pd.DataFrame(v) for k, v in subsets.items()}
    tables["finetune_sft"] = tables["finetune"].iloc[::2].reset_index(drop=True)
    tables["vqa"] = pd.DataFrame(vqa)
    kb = tables["kb"]
    for q in ("finetune", "val"):
        rows = []
        for r in tables[q].itertuples():
            order = (kb["speed_mps"] - r.speed_mps).abs().sort_values().index[:3]
            ids = kb.loc[order, "clip_id"].tolist()
            rows.append(dict(clip_id=r.clip_id, neighbor_ids=ids, neighbor_scores=[0.9, 0.8, 0.7]))
        tables[f"retrieve_{q}"] = pd.DataFrame(rows)
    return tables


_TINY_DIR = None


def tiny_vlm_dir():
    """The real tiny backbone (kept_lib.vlm.tiny_vlm.build_tiny_vlm), built once per test process."""
    global _TINY_DIR
    if _TINY_DIR is None:
        import atexit
        import shutil
        import tempfile
        from pathlib import Path

        from kept_lib.vlm.tiny_vlm import build_tiny_vlm
        from kept_lib.vlm.config import VLMConfig

        d = Path(tempfile.mkdtemp(prefix="kept_ft_tiny_"))
        atexit.register(shutil.rmtree, d, True)
        _TINY_DIR = build_tiny_vlm(d / "model", VLMConfig())
    return _TINY_DIR


def write_stage_inputs(root, tables, vqa: bool = False) -> None:
    """Lay out ``make_world``'s tables as the clips (c0), retrieve (r0) and backbone (b0, the tiny VLM)
    artifact folders a LoRA stage reads under ``root``; ``vqa``: also Stage A's VQA rows."""
    import json
    import shutil

    clips = root / "clips" / "c0"
    clips.mkdir(parents=True)
    for name in ("finetune", "finetune_sft", "kb", "val"):
        tables[name].to_parquet(clips / f"{name}.parquet")
    if vqa:
        tables["vqa"].to_parquet(clips / "vqa_objects.parquet")
    ret = root / "retrieve" / "r0"
    ret.mkdir(parents=True)
    tables["retrieve_finetune"].to_parquet(ret / "finetune.parquet")
    tables["retrieve_val"].to_parquet(ret / "val.parquet")
    bb = root / "backbone" / "b0"
    bb.mkdir(parents=True)
    shutil.copytree(tiny_vlm_dir(), bb / "model")
    (bb / "model_source.json").write_text(json.dumps({"kind": "tiny", "path": "model", "model_type": "qwen2_vl"}))

"""No model input reads after t0: perturb the world strictly after a cut, re-extract, compare every input.

For each cut keyframe position p, every ego pose and every annotation of every scene strictly after the
scene's keyframe p is moved, turned and (boxes) resized at random; the clips are extracted again from the
perturbed tables. For every clip whose t0 is at or before the cut:

- every clips column except the labels (``fut_*``) and the GT-derived navigation (``nav_*``, the UniAD/VAD
  command, marked ``†`` in every table) is bit-identical, and so are its VQA rows (t0 objects);
- every prompt string built from it is bit-identical: Stage B, Stage C and predict chats, under every input
  protocol (the command protocols with the original ``nav_*`` put back, which shows they are the only
  future-reading field);
- every baseline input and analytic baseline output is bit-identical (``mlp_features`` with and without
  ego status, both constant-velocity variants, CTRV);

while for the clip whose t0 is the cut, every future waypoint, speed, eval-agent row and training answer
changes. The perturbation is large (metres, tenths of a radian), so no tolerance can hide a read.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pandas as pd
import pytest
from nuscenes_fixture import read_tables

from kept_lib.clips.config import ClipsConfig
from kept_lib.clips.extract import extract_clips
from kept_lib.clips.schema import CLIPS_SCHEMA
from kept_lib.evaluation.baselines import (
    constant_velocity_current_speed,
    constant_velocity_last_displacement,
    constant_velocity_yaw_rate,
)
from kept_lib.evaluation.mlp_baseline import mlp_features
from kept_lib.finetune.samples import build_stage_b_samples, build_stage_c_samples
from kept_lib.input_protocol import INPUT_PROTOCOLS
from kept_lib.vlm.caches import ImageCache
from kept_lib.vlm.config import VLMConfig
from kept_lib.vlm.images import IMAGE_KEY
from kept_lib.vlm.predict import prediction_messages
from kept_lib.vlm.scene_inputs import scene_from_clip_row

LABEL_COLUMNS = {"fut_x", "fut_y", "fut_speed", "fut_valid", "fut_yaw", "fut_lidar_x", "fut_lidar_y", "fut_sdc_x", "fut_sdc_y"}
GT_NAVIGATION_COLUMNS = {"nav_command", "nav_x", "nav_y"}  # derived from the GT endpoint by definition
INPUT_COLUMNS = [c for c in CLIPS_SCHEMA.names if c not in LABEL_COLUMNS | GT_NAVIGATION_COLUMNS]
SUBSETS = {"encoder": ["scene-line"], "finetune": ["scene-circle"], "kb": ["scene-accel"], "val": [], "test": []}
#: Clip files whose rows are prompted as targets (finetune_sft rows are finetune rows; kb rows are the exemplars).
PROMPT_STEMS = ("encoder", "finetune")
CUTS = (6, 8, 10, 13)  # keyframe positions in a 20-keyframe scene; clips have t0 at 6 ... 13


def _yaw_quat(q: list[float], dyaw: float) -> list[float]:
    """``q`` turned by ``dyaw`` about the global z axis (Hamilton product q_z(dyaw) * q)."""
    c, s = math.cos(dyaw / 2), math.sin(dyaw / 2)
    w, x, y, z = q
    return [c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w]


def perturb_after(tables: dict[str, list], cut: dict[str, int], seed: int) -> dict[str, list]:
    """A copy of ``tables`` with every ego pose and annotation strictly after ``cut[scene]`` (µs) moved."""
    rng = np.random.RandomState(seed)
    out = copy.deepcopy(tables)
    scene_of_token = {r["token"]: r["name"] for r in out["scene"]}
    sample_scene = {r["token"]: scene_of_token[r["scene_token"]] for r in out["sample"]}
    sample_time = {r["token"]: r["timestamp"] for r in out["sample"]}
    pose_scene = {r["ego_pose_token"]: sample_scene[r["sample_token"]] for r in out["sample_data"]}
    n_pose = n_ann = 0
    for r in out["ego_pose"]:
        if r["timestamp"] > cut[pose_scene[r["token"]]]:
            r["translation"] = [r["translation"][0] + rng.normal(0, 2.0), r["translation"][1] + rng.normal(0, 2.0),
                                r["translation"][2] + rng.normal(0, 0.2)]
            r["rotation"] = _yaw_quat(r["rotation"], rng.uniform(-0.4, 0.4))
            n_pose += 1
    for r in out["sample_annotation"]:
        if sample_time[r["sample_token"]] > cut[sample_scene[r["sample_token"]]]:
            r["translation"] = [r["translation"][0] + rng.normal(0, 2.0), r["translation"][1] + rng.normal(0, 2.0),
                                r["translation"][2]]
            r["size"] = [v * rng.uniform(0.7, 1.4) for v in r["size"]]
            r["rotation"] = _yaw_quat(r["rotation"], rng.uniform(-1.0, 1.0))
            n_ann += 1
    assert n_pose and n_ann
    return out


def _cut_times(tables: dict[str, list], position: int) -> dict[str, int]:
    """Scene name -> timestamp (µs) of its keyframe at ``position``."""
    names = {r["token"]: r["name"] for r in tables["scene"]}
    by_scene: dict[str, list[int]] = {}
    for r in tables["sample"]:
        by_scene.setdefault(names[r["scene_token"]], []).append(r["timestamp"])
    return {s: sorted(ts)[min(position, len(ts) - 1)] for s, ts in by_scene.items()}


def _same(a, b) -> bool:
    """Bit-identical: float arrays by their bytes, everything else by value."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype.kind == "f":
        return a.tobytes() == b.tobytes()
    return bool((a == b).all())


def _chat_strings(messages) -> list[str]:
    """Every text item and every image (by its path key or path string) of a chat, in order."""
    out = []
    for m in messages:
        out.append(f"<{m['role']}>")
        for item in m["content"]:
            if item.get("type") == "text":
                out.append(item["text"])
            else:
                img = item["image"]
                out.append("image:" + (img if isinstance(img, str) else img.info[IMAGE_KEY]))
    return out


def _frame(cols: dict[str, np.ndarray]) -> pd.DataFrame:
    """A clips column dict as the DataFrame a stage reads (list columns as one array per row)."""
    return pd.DataFrame({k: list(v) if v.ndim == 2 else v for k, v in cols.items()})


@pytest.fixture(scope="module")
def world(fixture_root):
    tables = read_tables(fixture_root)
    cfg = ClipsConfig(on_missing_image="ignore", eval_agents_subsets=["encoder", "finetune", "kb"],
                      vqa_subsets=["encoder", "finetune", "kb"])
    return tables, cfg, extract_clips(tables, SUBSETS, cfg)


def _prompts(df: pd.DataFrame, kb: pd.DataFrame, root, cache: ImageCache) -> dict[tuple, list[str]]:
    """(builder, protocol, clip_id) -> the chat's strings (Stage B, Stage C, predict), with the answer apart."""
    retrieval = pd.DataFrame({"clip_id": df["clip_id"], "neighbor_ids": [list(kb["clip_id"][:2])] * len(df)})
    kb_rows = {r["clip_id"]: r for r in kb.to_dict("records")}
    out = {}
    for name, p in INPUT_PROTOCOLS.items():
        switches = dict(include_ego_status=p.ego_status, include_command=p.command)
        for s in build_stage_b_samples(df, **switches):
            out[("b", name, s["clip_id"])] = _chat_strings(s["messages"])
            out[("b answer", name, s["clip_id"])] = [s["answer"]]
        for s in build_stage_c_samples(df, retrieval, kb, top_k=2, **switches):
            out[("c", name, s["clip_id"])] = _chat_strings(s["messages"])
            out[("c answer", name, s["clip_id"])] = [s["answer"]]
        vlm = VLMConfig(input_protocol=name)
        for row in df.to_dict("records"):
            target = scene_from_clip_row(row, root, vlm.image_size, with_future=False, image_cache=cache)
            exemplars = [scene_from_clip_row(kb_rows[e], root, vlm.image_size, image_cache=cache)
                         for e in retrieval["neighbor_ids"][0]]
            out[("predict", name, row["clip_id"])] = _chat_strings(prediction_messages(target, exemplars, vlm))
    return out


@pytest.mark.parametrize("position", CUTS)
def test_inputs_at_or_before_t0_ignore_everything_after_it(world, fixture_root, position):
    tables, cfg, base = world
    cut = _cut_times(tables, position)
    moved = extract_clips(perturb_after(tables, cut, seed=position), SUBSETS, cfg)
    cache = ImageCache()
    kb = _frame(base.clips["kb"])  # the knowledge base is fixed data: exemplars come from the unperturbed world
    n_checked = n_at_cut = 0
    for stem, cols in base.clips.items():
        new = moved.clips[stem]
        assert list(new["clip_id"]) == list(cols["clip_id"])
        past = np.array([t <= cut[s] for t, s in zip(cols["t0_timestamp"], cols["scene_name"])], dtype=bool)
        at_cut = np.array([t == cut[s] for t, s in zip(cols["t0_timestamp"], cols["scene_name"])], dtype=bool)
        n_checked += int(past.sum())
        n_at_cut += int(at_cut.sum())
        for c in INPUT_COLUMNS:
            assert _same(cols[c][past], new[c][past]), f"{stem}.{c} reads after t0 (cut at keyframe {position})"
        for c in ("fut_x", "fut_y", "fut_speed"):  # the labels do see the perturbation, at every step
            assert (cols[c][at_cut] != new[c][at_cut]).all(), f"{stem}.{c} ignored the perturbed future"
        # Baseline inputs and the analytic baselines, built from the stage's own functions.
        a, b = _frame(_take(cols, past)), _frame(_take(new, past))
        if len(a) == 0:
            continue
        for ego in (False, True):
            assert _same(mlp_features(a, ego), mlp_features(b, ego))
        assert _same(constant_velocity_current_speed(a["speed_mps"]), constant_velocity_current_speed(b["speed_mps"]))
        assert _same(constant_velocity_yaw_rate(a["speed_mps"], a["yaw_rate"]),
                     constant_velocity_yaw_rate(b["speed_mps"], b["yaw_rate"]))
        assert _same(constant_velocity_last_displacement(np.stack(a["hist_x"]), np.stack(a["hist_y"])),
                     constant_velocity_last_displacement(np.stack(b["hist_x"]), np.stack(b["hist_y"])))
        if stem not in PROMPT_STEMS:
            continue
        # Prompts: the command protocols get the original nav_* back (the command reads the GT endpoint).
        b_nav = b.copy()
        for c in GT_NAVIGATION_COLUMNS:
            b_nav[c] = a[c]
        before, after, after_nav = (_prompts(d, kb, fixture_root, cache) for d in (a, b, b_nav))
        at_cut_ids = set(np.asarray(cols["clip_id"])[at_cut])
        for key, strings in before.items():
            builder, name, cid = key
            if builder.endswith("answer"):
                if cid in at_cut_ids:
                    assert after[key] != strings, f"{key}: the answer ignored the perturbed future"
                continue
            got = after[key] if not INPUT_PROTOCOLS[name].command else after_nav[key]
            assert got == strings, f"{key}: prompt reads after t0 (cut at keyframe {position})"
    assert n_checked >= 3 * (position - 5) and n_at_cut >= 3
    # VQA rows (objects at t0) of the clips up to the cut identical; eval agents of the clips at the cut all moved.
    t0_of = {cid: (t, s) for cols in base.clips.values()
             for cid, t, s in zip(cols["clip_id"], cols["t0_timestamp"], cols["scene_name"])}
    past_ids = [cid for cid, (t, s) in t0_of.items() if t <= cut[s]]
    ids_at_cut = {cid for cid, (t, s) in t0_of.items() if t == cut[s]}
    va, vb = (np.isin(v["clip_id"], past_ids) for v in (base.vqa_objects, moved.vqa_objects))
    assert va.any()
    for c in base.vqa_objects:
        assert _same(base.vqa_objects[c][va], moved.vqa_objects[c][vb]), f"vqa_objects.{c} reads after t0"
    rows = np.isin(base.eval_agents["clip_id"], list(ids_at_cut))
    assert rows.any() and (base.eval_agents["x"][rows] != moved.eval_agents["x"][rows]).all()


def _take(cols: dict[str, np.ndarray], keep: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[keep] for k, v in cols.items()}


def test_without_ego_status_no_t0_kinematics_reach_the_prompt(world, fixture_root):
    """With ego status off, changing every t0 kinematic column leaves every prompt unchanged."""
    _, _, base = world
    a = _frame(base.clips["finetune"])
    b = a.copy()
    for c in ("speed_mps", "speed_kmh", "accel_forward", "accel_left", "yaw_rate"):
        b[c] = b[c] + 7.25
    b["hist_speed"] = [np.r_[h[:-1], h[-1] + 7.25] for h in b["hist_speed"]]  # the t0 entry is the current speed
    kb = _frame(base.clips["kb"])
    cache = ImageCache()
    before, after = _prompts(a, kb, fixture_root, cache), _prompts(b, kb, fixture_root, cache)
    for key, strings in before.items():
        if not key[0].endswith("answer"):
            assert (after[key] == strings) == (not INPUT_PROTOCOLS[key[1]].ego_status), key

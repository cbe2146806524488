"""Before/after of issue 16's causal kinematics on the analytic baselines, without running the pipeline.

Run:
    .venv/bin/python bench/baseline_inputs_before_after.py                 # the default world's tables
    .venv/bin/python bench/baseline_inputs_before_after.py --dataroot /data/sets/nuscenes --version v1.0-trainval

The world is the default pipeline's synthetic world (``SyntheticWorldConfig.demo()`` tables, generated
without images into ``--world-dir``) or a real dataroot; the split and clips use the default configs. The
clips are extracted twice: with ``kept_lib.clips.geometry.ego_kinematics`` (causal, poses at or before
each keyframe) and with the central-difference stencil the project used before (k-1, k+1: the t0 speed read
the pose at t0+0.5 s), copied below as ``central_kinematics``. Printed, for the test subset:

- L2 (UniAD NoAvg, m, at 1 / 2 / 3 s and avg) of the analytic baselines under both: the current-speed
  CV and CTRV read the t0 speed (and yaw rate); the last-displacement CV reads past positions only, so its
  two rows must be equal (a check of the harness);
- the t0 speed difference (before - after), and how well the old t0 speed matches
  ``(backward chord speed + chord speed of the first future step) / 2`` (the issue's identity).

The MLP baselines and KEPT need training: the full pipeline run gives those (``kept run`` before/after).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from unittest import mock

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kept_lib.clips import extract as extract_mod  # noqa: E402
from kept_lib.clips.config import ClipsConfig, SplitConfig  # noqa: E402
from kept_lib.clips.geometry import wrap_angle  # noqa: E402
from kept_lib.evaluation.baselines import (  # noqa: E402
    constant_velocity_current_speed,
    constant_velocity_last_displacement,
    constant_velocity_yaw_rate,
)
from kept_lib.evaluation.metrics import l2_per_step, per_step_mean, reduce_horizons  # noqa: E402


def central_kinematics(xy, yaw, timestamp_us, scene_start, scene_end) -> dict[str, np.ndarray]:
    """The pre-issue-16 stencil (central differences over k-1, k+1), for comparison only: it reads ahead."""
    idx = np.arange(len(yaw))
    prev, nxt = np.maximum(idx - 1, scene_start), np.minimum(idx + 1, scene_end)
    dt = (timestamp_us[nxt] - timestamp_us[prev]).astype(np.float64) * 1e-6
    single = nxt == prev
    dt = np.where(single, 1.0, dt)
    dpsi = wrap_angle(yaw[nxt] - yaw[prev])
    half = 0.5 * dpsi
    small = np.abs(half) < 1e-8
    arc = np.where(small, 1.0 + half * half / 6.0, half / np.where(small, 1.0, np.sin(half)))
    speed = np.where(single, 0.0, np.linalg.norm(xy[nxt] - xy[prev], axis=1) * arc / dt)
    yaw_rate = np.where(single, 0.0, dpsi / dt)
    accel = np.where(single, 0.0, (speed[nxt] - speed[prev]) / dt)
    return {"speed": speed, "yaw_rate": yaw_rate, "accel_forward": accel, "accel_left": speed * yaw_rate}


def _world(args) -> tuple[Path, str]:
    if args.dataroot:
        return Path(args.dataroot), args.version
    from kept_lib.synthetic import SyntheticWorldConfig, generate_world

    cfg = SyntheticWorldConfig.demo().model_copy(update={"render_images": False})
    root = Path(args.world_dir)
    if not (root / cfg.version / "sample.json").is_file():
        generate_world(cfg, root)
    return root, cfg.version


def _noavg(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> dict[str, float]:
    r = reduce_horizons(per_step_mean(l2_per_step(pred, gt, valid), valid), "noavg")
    return {k: round(float(v), 3) for k, v in r.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world-dir", default=str(Path(tempfile.gettempdir()) / "kept_bench_default_world_tables"))
    p.add_argument("--dataroot", default=None, help="a real nuScenes dataroot instead of the synthetic world")
    p.add_argument("--version", default="v1.0-trainval")
    p.add_argument("--subset", default="test")
    args = p.parse_args()

    from nuscenes.nuscenes import NuScenes

    from kept_lib.clips.split import make_split, read_scene_samples
    from kept_lib.dataset import get_official_splits

    dataroot, version = _world(args)
    nusc = NuScenes(version, str(dataroot), verbose=False)
    split = make_split(read_scene_samples(dataroot, version), get_official_splits(dataroot, version), SplitConfig())
    cfg = ClipsConfig(on_missing_image="ignore")
    after = extract_mod.extract_clips(nusc, split["subsets"], cfg)
    with mock.patch.object(extract_mod, "ego_kinematics", central_kinematics):
        before = extract_mod.extract_clips(nusc, split["subsets"], cfg)

    report: dict = {"world": str(dataroot), "version": version, "subset": args.subset}
    rows = {}
    for name, res in (("before (central)", before), ("after (causal)", after)):
        c = res.clips[args.subset]
        gt = np.stack([c["fut_x"], c["fut_y"]], -1)
        valid = c["fut_valid"]
        rows[name] = {
            "constant_velocity_current_speed": _noavg(constant_velocity_current_speed(c["speed_mps"]), gt, valid),
            "constant_velocity_yaw_rate": _noavg(constant_velocity_yaw_rate(c["speed_mps"], c["yaw_rate"]), gt, valid),
            "constant_velocity_last_displacement": _noavg(
                constant_velocity_last_displacement(c["hist_x"], c["hist_y"]), gt, valid),
        }
    report["l2_noavg_m"] = rows
    b, a = before.clips[args.subset], after.clips[args.subset]
    d = b["speed_mps"] - a["speed_mps"]
    # Old t0 speed vs the mean of the chord speeds over (t0-0.5, t0) and (t0, t0+0.5), straight-line chords.
    back = np.hypot(b["hist_x"][:, 5], b["hist_y"][:, 5]) / 0.5
    ahead = np.hypot(b["fut_x"][:, 0], b["fut_y"][:, 0]) / 0.5
    ok = np.isfinite(ahead)
    report["t0_speed"] = {
        "n_clips": int(len(d)),
        "before_minus_after_mps": {"mean": round(float(d.mean()), 4), "mean_abs": round(float(np.abs(d).mean()), 4),
                                   "max_abs": round(float(np.abs(d).max()), 4)},
        "before_vs_mean_of_back_and_first_future_chord_mps": {
            "mean_abs": round(float(np.abs(b["speed_mps"][ok] - (back[ok] + ahead[ok]) / 2).mean()), 4)},
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()

"""A generated text corpus of vehicle kinematics: the tiny backbone's number prior (stage ``pretrain``).

A real VLM arrives knowing numbers; the tiny backbone starts from random weights. The ``pretrain`` stage
gives it that prior honestly, from a corpus that never touches the dataset: every sample is drawn from a
seeded motion model (speed, longitudinal acceleration and yaw rate, each of which may change at t0), rendered
with the one prompt builder of Stage C and inference (``kept_lib.vlm.prompts.build_messages``, task
``"front"``, no images): K reference scenes with their futures, then the target scene, answered in the
contract format. Each scene's 7 frame slots hold generated noise frames (``write_noise_frames``: flat
tints with pixel noise, no scene content), so that the model learns its number skills with image tokens
between the lines, where Stage C and inference put them, and learns that these frames carry nothing. The references are drawn *near* the target's motion, as retrieval would find them, so that
they hint at how the future departs from the past (a target's change at t0 is shared, noisily, by its
references), while the target's own past is what fixes its trajectory.

Units: m, m/s, m/s^2, rad/s; t0 ego frame (x forward, y left), history at t0-3.0 ... t0 and future at
t0+0.5 ... t0+3.0 s, as in ``SceneInputs``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kept_lib.clips.clip_columns import COMMANDS
from kept_lib.dataset.constants import FUTURE_TIMES_S, HISTORY_TIMES_S
from kept_lib.vlm.scene_inputs import SceneInputs

#: Integration step of the motion model (s): 10 ms keeps the sampled poses exact to ~1 mm.
_DT = 0.01


@dataclass(frozen=True)
class Motion:
    """One car's motion around t0: speed, acceleration and yaw rate before t0 and from t0 on.

    Attributes:
        speed: speed at t0 (m/s), >= 0.
        accel_past, accel_future: longitudinal acceleration before / from t0 (m/s^2); speed stays >= 0.
        yaw_rate_past, yaw_rate_future: yaw rate before / from t0 (rad/s).
    """

    speed: float
    accel_past: float
    accel_future: float
    yaw_rate_past: float
    yaw_rate_future: float


def draw_motion(rng: np.random.Generator, max_speed: float = 14.0, change_probability: float = 0.5,
                stopped_fraction: float = 0.2) -> Motion:
    """A random motion: ``stopped_fraction`` of the cars (nearly) stopped (U(0, 1) m/s), the rest at
    U(1, max_speed) m/s; 45 % turning.

    With ``change_probability`` the acceleration and yaw rate change at t0 (braking, starting, entering or
    leaving a curve), so that the past alone does not always give the future.
    """
    stopped = rng.random() < stopped_fraction
    speed = float(rng.uniform(0.0, 1.0) if stopped else rng.uniform(1.0, max_speed))
    accel = float(np.clip(rng.normal(0.0, 0.8), -3.0, 2.5))
    yaw = float(np.clip(rng.normal(0.0, 0.2), -0.8, 0.8)) if rng.random() < 0.45 else 0.0
    accel_f, yaw_f = accel, yaw
    if rng.random() < change_probability:
        accel_f = float(np.clip(accel + rng.normal(0.0, 1.0), -3.5, 2.5))
        yaw_f = float(np.clip(yaw + rng.normal(0.0, 0.1), -0.8, 0.8)) if rng.random() < 0.5 else yaw
    return Motion(speed, accel, accel_f, yaw, yaw_f)


def similar_motion(rng: np.random.Generator, m: Motion, spread: float) -> Motion:
    """A motion near ``m`` (a retrieved neighbour): every parameter perturbed by ``spread`` x its scale."""
    accel_past = m.accel_past + rng.normal(0.0, 0.5 * spread)
    yaw_past = m.yaw_rate_past + rng.normal(0.0, 0.05 * spread)
    return Motion(
        speed=float(max(0.0, m.speed + rng.normal(0.0, 1.5 * spread))),
        accel_past=float(accel_past),
        accel_future=float(accel_past + (m.accel_future - m.accel_past) + rng.normal(0.0, 0.3 * spread)),
        yaw_rate_past=float(yaw_past),
        yaw_rate_future=float(yaw_past + (m.yaw_rate_future - m.yaw_rate_past) + rng.normal(0.0, 0.02 * spread)),
    )


def _integrate(speed0: float, accel: float, yaw_rate: float, times: np.ndarray) -> tuple[np.ndarray, ...]:
    """Poses at ``times`` (all >= 0 or all <= 0) from t0's pose (0, 0, heading 0) at constant accel / yaw rate.

    Returns (x, y, speed), each shaped like ``times``; the speed never goes below 0 (a stopped car stays).
    """
    sign = 1.0 if times.max(initial=0.0) > 0 else -1.0
    horizon = float(np.abs(times).max(initial=0.0))
    n = int(round(horizon / _DT))
    t = sign * _DT * np.arange(n + 1)  # (n+1,) from 0 towards the horizon
    v = np.maximum(speed0 + accel * t, 0.0)
    heading = yaw_rate * t
    # trapezoidal integration of the velocity vector, signed by the direction of time
    vx, vy = v * np.cos(heading), v * np.sin(heading)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (vx[1:] + vx[:-1]) * sign * _DT)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (vy[1:] + vy[:-1]) * sign * _DT)])
    idx = np.rint(np.abs(times) / _DT).astype(int)
    return x[idx], y[idx], v[idx]


def write_noise_frames(folder: Path, n: int, size: tuple[int, int], seed: int) -> list[str]:
    """Write ``n`` content-free frames (a random tint plus pixel noise) as JPEGs; their names, sorted.

    Args:
        folder: where to write ``noise_000.jpg`` ...
        n: how many frames.
        size: (width, height), the ``VLMConfig.image_size`` every frame is resized to anyway.
        seed: seeds the tints and the noise.
    """
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    names = []
    for i in range(n):
        tint = rng.uniform(30, 220, 3)  # (3,) RGB
        pixels = np.clip(tint + rng.normal(0, 25, (size[1], size[0], 3)), 0, 255).astype(np.uint8)  # (H, W, 3)
        name = f"noise_{i:03d}.jpg"
        Image.fromarray(pixels).save(folder / name, quality=90)
        names.append(name)
    return names


def motion_scene(m: Motion, clip_id: str = "", command_threshold_m: float = 2.0,
                 frames: Sequence[str] | None = None) -> SceneInputs:
    """The text-only ``SceneInputs`` of a motion: 7 past poses, the t0 ego status, command and future.

    The command comes from the future end point's lateral offset, as the clips stage derives it
    (``clips.command_threshold_m``): >= threshold TURN LEFT, <= -threshold TURN RIGHT, else KEEP FORWARD.
    """
    past_t = np.asarray(HISTORY_TIMES_S, dtype=np.float64)  # (7,) -3.0 ... 0.0
    hx, hy, hv = _integrate(m.speed, m.accel_past, m.yaw_rate_past, past_t)
    fut_t = np.asarray(FUTURE_TIMES_S, dtype=np.float64)  # (6,)
    fx, fy, fv = _integrate(m.speed, m.accel_future, m.yaw_rate_future, fut_t)
    end_y = float(fy[-1])
    command = COMMANDS[0] if end_y >= command_threshold_m else COMMANDS[1] if end_y <= -command_threshold_m else COMMANDS[2]
    return SceneInputs(
        front_images=None if frames is None else list(frames),  # type: ignore[arg-type]  # paths, as Stage C samples
        surround_images=None,
        hist_x=hx, hist_y=hy, hist_speed_mps=hv,
        speed_mps=m.speed,
        accel_forward=m.accel_past if m.speed > 0 else 0.0,
        accel_left=m.speed * m.yaw_rate_past,
        yaw_rate=m.yaw_rate_past,
        nav_command=command,
        future=(fx, fy, fv),
        clip_id=clip_id,
    )


def kinematics_samples(
    n: int,
    *,
    top_k: int,
    include_ego_status: bool,
    include_command: bool,
    seed: int,
    reference_spread: float = 1.0,
    change_probability: float = 0.5,
    stopped_fraction: float = 0.2,
    max_speed: float = 14.0,
    command_threshold_m: float = 2.0,
    id_prefix: str = "k",
    frame_paths: Sequence[str] = (),
) -> list[dict[str, Any]]:
    """``n`` SFT samples (the ``kept_lib.finetune.samples`` format) of the kinematics corpus.

    Each sample has ``top_k`` references drawn around the target's motion (``similar_motion`` with a
    spread drawn in [0.25, 2] x ``reference_spread``, so some references are close and some are not),
    then the target; the answer is the target's future in the contract format. With ``frame_paths`` each
    scene's 7 frame slots get paths drawn from it (relative to the root the samples are read from), as
    Stage C samples hold their camera frames; without, the prompts are text only. Deterministic in ``seed``.
    """
    from kept_lib.finetune.samples import split_messages
    from kept_lib.vlm.prompts import build_messages

    rng = np.random.default_rng(seed)
    out = []
    n_frames = len(HISTORY_TIMES_S)

    def frames():
        return [frame_paths[j] for j in rng.integers(0, len(frame_paths), n_frames)] if frame_paths else None

    for i in range(n):
        m = draw_motion(rng, max_speed=max_speed, change_probability=change_probability,
                        stopped_fraction=stopped_fraction)
        target = motion_scene(m, f"{id_prefix}/{i}", command_threshold_m, frames())
        spreads = rng.uniform(0.25, 2.0, top_k) * reference_spread
        refs = [motion_scene(similar_motion(rng, m, float(s)), f"{id_prefix}/{i}/ref{j}", command_threshold_m, frames())
                for j, s in enumerate(spreads)]
        msgs, answer = split_messages(
            build_messages(target, refs, include_ego_status, task="front", with_answer=True,
                           include_command=include_command)
        )
        out.append({"id": f"{id_prefix}/{i}", "task": "kinematics", "clip_id": target.clip_id,
                    "exemplar_ids": [r.clip_id for r in refs], "messages": msgs, "answer": answer})
    return out


__all__ = ["Motion", "draw_motion", "kinematics_samples", "motion_scene", "similar_motion",
           "write_noise_frames"]

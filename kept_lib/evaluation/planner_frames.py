"""The two frames a planner's waypoints come in, and the conversion between them.

A planner file (``kept_lib.evaluation.export``) holds the 6 waypoints at +0.5 … +3.0 s of each nuScenes
keyframe, in metres, in one of two frames:

- ``ego``: the project's frame: the t0 ego pose (rear axle, ``ego_pose`` of LIDAR_TOP), x forward, y left;
  the point is the rear-axle ego origin, as in the clips' ``fut_x`` / ``fut_y``.
- ``lidar``: the t0 LIDAR_TOP frame of UniAD / VAD / ST-P3 (x right, y forward, origin at the sensor), with
  the point those benchmarks take as "the ego position": the LIDAR_TOP origin of each future keyframe
  (reference/planning-metrics.md §1.2).

The LiDAR conversion uses each sample's own LIDAR_TOP ``calibrated_sensor`` (translation ℓ and rotation
R_l, sensor → ego) from the dataset tables; the clips do not store it. With P_t the rear-axle point at step t
and ψ_t its heading in the t0 ego frame, the future LiDAR origin is ``Q_t = P_t + R(ψ_t) ℓ_xy`` and its t0
LiDAR coordinates ``q_t = (R_lᵀ)[:2, :2] (Q_t − ℓ_xy)`` (planar motion: Q_t and ℓ are at the same height).
A planner's output has no heading, so ψ_t is the direction of the last 0.5 s chord of the trajectory (the
rear axle moves along the car's heading), held at the previous heading while the chord is shorter than
``HEADING_MIN_CHORD_M`` or points backwards; ψ_0 = 0. This costs ~d·Δψ/2 per step in turns (d ≈ 0.94 m,
Δψ the heading change per 0.5 s; 0.07 m at 0.3 rad/s) against a planner that knows its heading. The
inverse (lidar → ego) solves the same relation in closed form step by step, so ``export`` then ``score`` of
one trajectory gives it back to rounding.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from kept_lib.dataset.constants import LIDAR_CHANNEL
from kept_lib.engine.stage_api import StageInputError

FRAMES = ("ego", "lidar")
#: Chords shorter than this (m per 0.5 s, i.e. below 2 m/s) keep the previous heading: at the contract's
#: 0.1 m precision a shorter chord's direction is noise.
HEADING_MIN_CHORD_M = 1.0


def lidar_calibrations(dataroot: Path, version: str, sample_tokens: Sequence[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The LIDAR_TOP calibration of the keyframes ``sample_tokens``, read from the nuScenes tables.

    Returns:
        sample_token -> (translation (3,) m, rotation matrix (3, 3)), both sensor → ego.

    Raises:
        StageInputError: a table is missing or unreadable, or a sample has no LIDAR_TOP keyframe.
    """
    from pyquaternion import Quaternion

    table_dir = Path(dataroot) / version
    tables = {}
    for name in ("sample_data", "calibrated_sensor", "sensor"):
        try:
            with open(table_dir / f"{name}.json", encoding="utf-8") as f:
                tables[name] = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise StageInputError(f"dataset table {table_dir / (name + '.json')}: {e}") from e
    lidar_sensors = {r["token"] for r in tables["sensor"] if r.get("channel") == LIDAR_CHANNEL}
    calib = {r["token"]: r for r in tables["calibrated_sensor"] if r.get("sensor_token") in lidar_sensors}
    wanted = set(map(str, sample_tokens))
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for r in tables["sample_data"]:
        tok = r.get("sample_token")
        if tok in wanted and r.get("is_key_frame", True) and r.get("calibrated_sensor_token") in calib:
            cs = calib[r["calibrated_sensor_token"]]
            out[tok] = (np.asarray(cs["translation"], np.float64), Quaternion(cs["rotation"]).rotation_matrix)
    missing = sorted(wanted - set(out))
    if missing:
        raise StageInputError(f"{table_dir}: no {LIDAR_CHANNEL} keyframe sample_data for {len(missing)} samples, "
                              f"e.g. {missing[0]!r}")
    return out


def _rot(psi: float) -> np.ndarray:
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s], [s, c]])


def _chord_heading(chord: np.ndarray, psi_prev: float) -> float:
    """Heading after a chord: its direction, unless it is too short or points backwards (then held)."""
    r = float(np.hypot(*chord))
    if r < HEADING_MIN_CHORD_M:
        return psi_prev
    theta = math.atan2(chord[1], chord[0])
    return theta if math.cos(theta - psi_prev) > 0 else psi_prev


def ego_to_lidar(traj: np.ndarray, translation: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Rear-axle waypoints in the t0 ego frame -> future LIDAR_TOP origins in the t0 LiDAR frame.

    Args:
        traj: (6, 2) x forward, y left, m. translation: (3,) and rotation: (3, 3) LIDAR_TOP sensor → ego.

    Returns:
        (6, 2) x right, y forward, m (the module docstring gives the formula and the heading estimate).
    """
    lever = np.asarray(translation, np.float64)[:2]
    to_lidar = np.asarray(rotation, np.float64).T[:2, :2]
    out = np.empty((len(traj), 2))
    prev, psi = np.zeros(2), 0.0
    for t, p in enumerate(np.asarray(traj, np.float64)):
        psi = _chord_heading(p - prev, psi)
        out[t] = to_lidar @ (p + _rot(psi) @ lever - lever)
        prev = p
    return out


def lidar_to_ego(traj: np.ndarray, translation: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """The inverse of ``ego_to_lidar``: future LIDAR_TOP origins (t0 LiDAR frame) -> rear-axle waypoints (t0 ego).

    Step by step: with w = Q_t − P_{t−1}, a chord of length r and direction θ satisfies
    w = (r + ℓx) u(θ) + ℓy u⊥(θ), so r + ℓx = sqrt(|w|² − ℓy²) and θ = atan2(w) − atan2(ℓy, r + ℓx); when that
    chord would not set the heading (short or backwards), the held heading gives P_t = Q_t − R(ψ_{t−1}) ℓ.
    """
    lever = np.asarray(translation, np.float64)[:2]
    from_lidar = np.linalg.inv(np.asarray(rotation, np.float64).T[:2, :2])
    out = np.empty((len(traj), 2))
    prev, psi = np.zeros(2), 0.0
    for t, q in enumerate(np.asarray(traj, np.float64)):
        origin = from_lidar @ q + lever  # the future LiDAR origin in the t0 ego frame
        w = origin - prev
        m2 = float(w @ w) - lever[1] ** 2
        point = None
        if m2 > 0:
            r_plus = math.sqrt(m2)
            r = r_plus - lever[0]
            theta = math.atan2(w[1], w[0]) - math.atan2(lever[1], r_plus)
            if r >= HEADING_MIN_CHORD_M and math.cos(theta - psi) > 0:
                point, psi = prev + r * np.array([math.cos(theta), math.sin(theta)]), theta
        if point is None:
            point = origin - _rot(psi) @ lever
        out[t] = point
        prev = point
    return out

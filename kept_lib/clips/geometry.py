"""Vectorised pose geometry: quaternions to rotation matrices, the t0 ego frame, ego kinematics.

Conventions (nuScenes): quaternions are ``(w, x, y, z)``, rotations map the body frame to the
global frame (``p_global = R @ p_body + t``), the ego body frame is x forward, y left, z up.
Everything here works on whole arrays, one call per table, never one call per pose.
"""

from __future__ import annotations

import numpy as np


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of unit quaternions, the same matrices as ``pyquaternion.Quaternion.rotation_matrix``.

    Args:
        q: ``(N, 4)`` quaternions ``(w, x, y, z)``; normalised here because stored ones carry
            rounding error.

    Returns:
        ``(N, 3, 3)`` rotation matrices.
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def yaw_of(rot: np.ndarray) -> np.ndarray:
    """Heading (rad) of the body x axis projected on the ground plane, ``(..., 3, 3) -> (...)``."""
    return np.arctan2(rot[..., 1, 0], rot[..., 0, 0])


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap angles to ``[-pi, pi)``."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def to_frame(points: np.ndarray, origin: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Express global points in the frames ``(origin, rot)``: ``R^T (p - t)``.

    Args:
        points: ``(M, T, 3)`` global points, T points per frame.
        origin: ``(M, 3)`` frame origins (global).
        rot: ``(M, 3, 3)`` frame rotations (body to global).

    Returns:
        ``(M, T, 3)`` points in each frame.
    """
    d = points - origin[:, None, :]
    # p_body = R^T d  ->  p_body[i] = sum_j R[j, i] d[j]
    return np.einsum("mji,mtj->mti", rot, d)


def ego_kinematics(
    xy: np.ndarray,
    yaw: np.ndarray,
    timestamp_us: np.ndarray,
    scene_start: np.ndarray,
    scene_end: np.ndarray,
) -> dict[str, np.ndarray]:
    """Speed, yaw rate and body-frame accelerations at every keyframe, from poses only.

    Stencil: central differences over the neighbouring keyframes ``k-1, k+1`` of the same scene,
    one-sided (``k, k+1`` or ``k-1, k``) at a scene's first and last keyframe.

    - yaw rate = wrapped heading change / time. Exact for a constant yaw rate.
    - speed = chord length / time x ``(dpsi/2) / sin(dpsi/2)``, where ``dpsi`` is the heading change
      over the same stencil. The factor turns the chord into the arc of constant curvature joining
      the two poses (no side slip), so constant speed on a circle gives exactly ``v`` (a plain chord
      gives ``v sin(w dt)/(w dt)``, 0.4 % low at 0.3 rad/s over 1 s); on a straight line the factor is 1
      and the central difference is exact for constant acceleration.
    - forward acceleration = the same stencil applied to the speed.
    - leftward acceleration = speed x yaw rate, the centripetal term of a vehicle without side slip
      (``v^2 / r`` on a circle).

    Args:
        xy: ``(N, 2)`` global ego positions, keyframes sorted by scene then time.
        yaw: ``(N,)`` global ego headings (rad).
        timestamp_us: ``(N,)`` int64 keyframe times in µs.
        scene_start: ``(N,)`` index of the first keyframe of each row's scene.
        scene_end: ``(N,)`` index of the last keyframe of each row's scene.

    Returns:
        dict of ``(N,)`` float64 arrays: ``speed`` (m/s), ``yaw_rate`` (rad/s), ``accel_forward`` and
        ``accel_left`` (m/s²). A scene with a single keyframe gets zeros.

    Raises:
        ValueError: two keyframes of one scene share a timestamp (the index of the first is named).
    """
    n = len(yaw)
    idx = np.arange(n)
    prev = np.maximum(idx - 1, scene_start)
    nxt = np.minimum(idx + 1, scene_end)
    dt = (timestamp_us[nxt] - timestamp_us[prev]).astype(np.float64) * 1e-6
    single = nxt == prev
    bad = ~single & (dt <= 0)
    if bad.any():
        raise ValueError(f"keyframe {int(idx[bad][0])}: non-increasing timestamps within a scene")
    dt_safe = np.where(single, 1.0, dt)
    dpsi = wrap_angle(yaw[nxt] - yaw[prev])
    chord = np.linalg.norm(xy[nxt] - xy[prev], axis=1)
    half = 0.5 * dpsi
    small = np.abs(half) < 1e-8
    arc_factor = np.where(small, 1.0 + half * half / 6.0, half / np.where(small, 1.0, np.sin(half)))
    speed = np.where(single, 0.0, chord * arc_factor / dt_safe)
    yaw_rate = np.where(single, 0.0, dpsi / dt_safe)
    accel_forward = np.where(single, 0.0, (speed[nxt] - speed[prev]) / dt_safe)
    accel_left = speed * yaw_rate
    return {"speed": speed, "yaw_rate": yaw_rate, "accel_forward": accel_forward, "accel_left": accel_left}

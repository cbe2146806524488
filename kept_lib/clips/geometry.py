"""Vectorised pose geometry: quaternions to rotation matrices, the t0 ego frame, ego kinematics.

Conventions (nuScenes): quaternions are ``(w, x, y, z)``, rotations map the body frame to the
global frame (``p_global = R @ p_body + t``), the ego body frame is x forward, y left, z up.
Everything here works on whole arrays, one call per table, never one call per pose.
"""

from __future__ import annotations

import math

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


def atan2(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``arctan2`` through the C library's scalar ``atan2``, element by element, ``(...) , (...) -> (...)``.

    numpy's own ``arctan2`` runs SIMD kernels (AVX-512 SVML) on the body of an array and the scalar libm on its
    unaligned head and tail, which differ in the last bit; which elements land where depends on the array's
    memory alignment, so one input gave other bytes from one process to the next (a heading of exactly pi then
    wrapped to -pi). One code path for every element makes a recompute byte-identical (docs/reproducibility.md).
    """
    y, x = np.broadcast_arrays(np.asarray(y, np.float64), np.asarray(x, np.float64))
    out = np.fromiter(map(math.atan2, y.ravel().tolist(), x.ravel().tolist()), np.float64, count=y.size)
    return out.reshape(y.shape)


def yaw_of(rot: np.ndarray) -> np.ndarray:
    """Heading (rad) of the body x axis projected on the ground plane, ``(..., 3, 3) -> (...)``."""
    return atan2(rot[..., 1, 0], rot[..., 0, 0])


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


def yaw_rotation(yaw: np.ndarray) -> np.ndarray:
    """Rotations about z by ``yaw``: ``(...,) -> (..., 3, 3)`` (a pose's heading without its pitch and roll)."""
    c, s = np.cos(yaw), np.sin(yaw)
    r = np.zeros(np.shape(yaw) + (3, 3))
    r[..., 0, 0], r[..., 0, 1], r[..., 1, 0], r[..., 1, 1], r[..., 2, 2] = c, -s, s, c, 1.0
    return r


def to_sensor_frame(points: np.ndarray, ego_origin: np.ndarray, ego_rot: np.ndarray, sensor_t: np.ndarray,
                    sensor_rot: np.ndarray) -> np.ndarray:
    """Express global points in a sensor frame: ``R_s^T (R_e^T (p - t_e) - t_s)`` (the nuScenes converters' chain).

    Args:
        points: ``(M, T, 3)`` global points.
        ego_origin, ego_rot: ``(M, 3)``, ``(M, 3, 3)`` the ego pose (body to global).
        sensor_t, sensor_rot: ``(M, 3)``, ``(M, 3, 3)`` the sensor's calibration (sensor to ego).

    Returns:
        ``(M, T, 3)``.
    """
    ego = to_frame(points, ego_origin, ego_rot)
    return to_frame(ego, sensor_t, sensor_rot)


def ego_kinematics(
    xy: np.ndarray,
    yaw: np.ndarray,
    timestamp_us: np.ndarray,
    scene_start: np.ndarray,
    scene_end: np.ndarray,
) -> dict[str, np.ndarray]:
    """Speed, yaw rate and body-frame accelerations at every keyframe, causally: from poses at or before it.

    Stencil (docs/data.md, *Ego kinematics*): over each interval ``j`` between keyframes ``j-1`` and ``j``
    of one scene, the interval speed ``u_j`` (the arc-corrected chord, below) and yaw rate ``r_j`` (the
    wrapped heading change over the time) are exact at the interval's midpoint ``m_j`` for a constant
    acceleration (constant yaw acceleration). The value at keyframe ``k`` extrapolates the line through
    the two last intervals, ``(m_{k-1}, u_{k-1})`` and ``(m_k, u_k)``, to ``t_k`` (a second-order backward
    difference over the poses ``k-2, k-1, k``; on evenly spaced keyframes ``v_k = (3 u_k - u_{k-1}) / 2``):

    - speed ``v_k = u_k + (t_k - m_k) (u_k - u_{k-1}) / (m_k - m_{k-1})``, clipped at 0 (near a stop the
      line can cross zero). Exact for constant acceleration; under a constant jerk ``J`` it is ``J dt^2 / 3``
      low (0.083 m/s per m/s^3 at 2 Hz), where the plain backward difference ``u_k`` lags ``dt/2``
      (``a dt / 2`` low: 0.75 m/s when braking at 3 m/s^2).
    - yaw rate: the same extrapolation of ``r``.
    - forward acceleration: that line's slope, ``(u_k - u_{k-1}) / (m_k - m_{k-1})``: exact for constant
      acceleration, otherwise the acceleration at ``t_{k-1}`` (it lags ``dt``, 0.5 s at 2 Hz).
    - leftward acceleration = speed x yaw rate, the centripetal term of a vehicle without side slip.

    The chord over an interval becomes the arc of constant curvature joining its two poses (no side
    slip): ``u = chord / dt x (dpsi/2) / sin(dpsi/2)``, so constant speed on a circle gives exactly ``v``.

    Scene starts, where fewer intervals exist: the second keyframe takes the first-order backward values
    (``u``, ``r``; acceleration 0); the first keyframe takes the second keyframe's, i.e. reads one pose
    ahead. The first keyframe of a scene is never a clip's t0 (a clip has 6 earlier keyframes), so for
    every clip each value still reads only poses at or before its t0.

    Args:
        xy: ``(N, 2)`` global ego positions, keyframes sorted by scene then time.
        yaw: ``(N,)`` global ego headings (rad).
        timestamp_us: ``(N,)`` int64 keyframe (pose) times in µs.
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
    # Interval j ends at keyframe j; at a scene's first keyframe it is the scene's first interval (start, start+1).
    end = np.where(idx > scene_start, idx, np.minimum(idx + 1, scene_end))
    beg = np.maximum(end - 1, scene_start)
    single = end == beg  # a one-keyframe scene: no interval at all
    t = timestamp_us.astype(np.float64) * 1e-6
    dt = t[end] - t[beg]
    bad = ~single & (dt <= 0)
    if bad.any():
        raise ValueError(f"keyframe {int(beg[bad][0])}: non-increasing timestamps within a scene")
    dt_safe = np.where(single, 1.0, dt)
    dpsi = wrap_angle(yaw[end] - yaw[beg])
    chord = np.linalg.norm(xy[end] - xy[beg], axis=1)
    half = 0.5 * dpsi
    small = np.abs(half) < 1e-8
    arc_factor = np.where(small, 1.0 + half * half / 6.0, half / np.where(small, 1.0, np.sin(half)))
    u = np.where(single, 0.0, chord * arc_factor / dt_safe)  # interval speed, exact at the midpoint
    r = np.where(single, 0.0, dpsi / dt_safe)  # interval yaw rate
    mid = 0.5 * (t[end] + t[beg])
    # The previous interval exists from the scene's third keyframe on.
    has_prev = idx >= scene_start + 2
    prev = np.where(has_prev, idx - 1, idx)
    gap = np.where(has_prev, mid - mid[prev], 1.0)  # m_k - m_{k-1} > 0
    lead = np.where(has_prev, t - mid, 0.0)  # t_k - m_k
    accel_forward = np.where(has_prev, (u - u[prev]) / gap, 0.0)
    speed = np.maximum(u + lead * accel_forward, 0.0)
    yaw_rate = r + lead * np.where(has_prev, (r - r[prev]) / gap, 0.0)
    accel_left = speed * yaw_rate
    return {"speed": speed, "yaw_rate": yaw_rate, "accel_forward": accel_forward, "accel_left": accel_left}

"""Vectorised geometry against pyquaternion and analytic kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pyquaternion import Quaternion

from kept_lib.clips.geometry import ego_kinematics, quaternion_to_matrix, to_frame, wrap_angle, yaw_of


def test_quaternion_matrix_matches_pyquaternion():
    rng = np.random.RandomState(0)
    q = rng.normal(size=(50, 4))
    got = quaternion_to_matrix(q)
    for qi, r in zip(q, got):
        np.testing.assert_allclose(r, Quaternion(qi / np.linalg.norm(qi)).rotation_matrix, atol=1e-12)


def test_to_frame_inverts_the_pose():
    rng = np.random.RandomState(1)
    rot = quaternion_to_matrix(rng.normal(size=(4, 4)))
    origin = rng.normal(size=(4, 3)) * 100
    body = rng.normal(size=(4, 5, 3))
    world = np.einsum("mij,mtj->mti", rot, body) + origin[:, None]
    np.testing.assert_allclose(to_frame(world, origin, rot), body, atol=1e-9)


def test_yaw_and_wrap():
    yaws = np.array([-3.0, -1.0, 0.0, 0.5, 3.1])
    rot = quaternion_to_matrix(np.array([Quaternion(axis=[0, 0, 1], angle=y).elements for y in yaws]))
    np.testing.assert_allclose(yaw_of(rot), yaws, atol=1e-12)
    assert wrap_angle(np.array([3 * math.pi / 2]))[0] == pytest.approx(-math.pi / 2)


def _one_scene(n):
    return np.zeros(n, dtype=int), np.full(n, n - 1)


def test_circle_gives_exact_speed_yaw_rate_lateral_accel():
    r, v, dt, n = 15.0, 7.0, 0.5, 12
    w = v / r
    phi = 0.2 + w * dt * np.arange(n)
    xy = np.stack([r * np.cos(phi), r * np.sin(phi)], 1)
    ts = (np.arange(n) * dt * 1e6).astype(np.int64)
    k = ego_kinematics(xy, wrap_angle(phi + math.pi / 2), ts, *_one_scene(n))
    np.testing.assert_allclose(k["speed"], v, atol=1e-9)  # ends included: the arc factor is exact here
    np.testing.assert_allclose(k["yaw_rate"], w, atol=1e-9)
    np.testing.assert_allclose(k["accel_left"], v * v / r, atol=1e-9)
    np.testing.assert_allclose(k["accel_forward"], 0.0, atol=1e-9)


def test_constant_acceleration_line_exact_from_the_third_keyframe():
    v0, a, dt, n = 2.0, 1.5, 0.5, 10
    t = np.arange(n) * dt
    s = v0 * t + 0.5 * a * t**2
    xy = np.stack([s, np.zeros(n)], 1)
    k = ego_kinematics(xy, np.zeros(n), (t * 1e6).astype(np.int64), *_one_scene(n))
    np.testing.assert_allclose(k["speed"][2:], v0 + a * t[2:], atol=1e-9)  # the scene's last keyframe too
    np.testing.assert_allclose(k["accel_forward"][2:], a, atol=1e-9)
    # second keyframe: one interval, first-order backward (mid-interval speed, no acceleration yet);
    # first keyframe: the same interval, the only one it has
    assert k["speed"][1] == pytest.approx(v0 + a * dt / 2, abs=1e-9)
    assert k["speed"][0] == pytest.approx(v0 + a * dt / 2, abs=1e-9)
    assert k["accel_forward"][0] == k["accel_forward"][1] == 0.0
    np.testing.assert_allclose(k["yaw_rate"], 0.0, atol=0)


def test_stated_error_under_constant_jerk_and_uneven_keyframes():
    # docs/data.md: speed J dt^2 / 3 low, acceleration = the value at t_{k-1} (exact for a quadratic speed)
    v0, a, jerk, dt, n = 3.0, 0.5, 1.0, 0.5, 12
    t = np.arange(n) * dt
    s = v0 * t + a * t**2 / 2 + jerk * t**3 / 6
    k = ego_kinematics(np.stack([s, np.zeros(n)], 1), np.zeros(n), (t * 1e6).astype(np.int64), *_one_scene(n))
    np.testing.assert_allclose(k["speed"][2:], v0 + a * t[2:] + jerk * t[2:] ** 2 / 2 - jerk * dt**2 / 3, atol=1e-9)
    np.testing.assert_allclose(k["accel_forward"][2:], a + jerk * (t[2:] - dt), atol=1e-9)
    # uneven spacing (nuScenes keyframes are ~0.5 s apart, not exactly): still exact for constant acceleration
    ts = np.cumsum(np.r_[0, np.random.RandomState(0).randint(400_000, 600_000, n - 1)]).astype(np.int64)
    t = ts * 1e-6
    s = v0 * t + a * t**2 / 2
    k = ego_kinematics(np.stack([s, np.zeros(n)], 1), np.zeros(n), ts, *_one_scene(n))
    np.testing.assert_allclose(k["speed"][2:], v0 + a * t[2:], atol=1e-9)
    np.testing.assert_allclose(k["accel_forward"][2:], a, atol=1e-9)


def test_each_keyframe_reads_no_later_pose():
    rng = np.random.RandomState(3)
    n = 15
    xy = np.cumsum(rng.uniform(0.5, 4, (n, 2)), axis=0)
    yaw = np.cumsum(rng.normal(0, 0.1, n))
    ts = (np.arange(n) * 0.5e6).astype(np.int64)
    base = ego_kinematics(xy, yaw, ts, *_one_scene(n))
    for k in range(1, n - 1):  # from the second keyframe on (the first reads the second, see the docstring)
        xy2, yaw2 = xy.copy(), yaw.copy()
        xy2[k + 1:] += rng.normal(0, 3, (n - k - 1, 2))
        yaw2[k + 1:] += rng.normal(0, 0.5, n - k - 1)
        moved = ego_kinematics(xy2, yaw2, ts, *_one_scene(n))
        for name, v in base.items():
            assert v[: k + 1].tobytes() == moved[name][: k + 1].tobytes(), (name, k)


def test_speed_is_clipped_at_zero_when_stopping():
    # hard stop: the extrapolated line crosses zero before the third keyframe
    s = np.array([0.0, 2.0, 2.2, 2.2])
    k = ego_kinematics(np.stack([s, np.zeros(4)], 1), np.zeros(4), (np.arange(4) * 0.5e6).astype(np.int64),
                       *_one_scene(4))
    assert k["speed"][2] == 0.0 and k["speed"][3] == 0.0 and k["accel_forward"][2] < 0


def test_scenes_do_not_leak_into_each_other_and_duplicates_raise():
    # two scenes back to back; the second starts far away: a leak would show as a huge speed
    xy = np.array([[0, 0], [1, 0], [2, 0], [1000, 0], [1001, 0]], dtype=float)
    ts = np.array([0, 500_000, 1_000_000, 0, 500_000], dtype=np.int64)
    start = np.array([0, 0, 0, 3, 3])
    end = np.array([2, 2, 2, 4, 4])
    k = ego_kinematics(xy, np.zeros(5), ts, start, end)
    np.testing.assert_allclose(k["speed"], 2.0)
    with pytest.raises(ValueError, match="non-increasing"):
        ego_kinematics(xy, np.zeros(5), np.array([0, 0, 1, 0, 5], dtype=np.int64), start, end)


def test_atan2_gives_every_element_the_same_bits_wherever_it_sits_in_memory():
    """numpy's arctan2 takes SIMD kernels for an array's aligned body and libm for its head and tail, so one
    heading came out in other bits from one process to the next (a difference of exactly pi wrapping to -pi).
    ``atan2`` equals ``math.atan2`` bit for bit at every offset of the same values."""
    import math

    import numpy as np

    from kept_lib.clips.geometry import atan2

    rng = np.random.default_rng(0)
    y, x = rng.normal(size=4099), rng.normal(size=4099)
    y[::7], x[::7] = 1e-16, -1.0  # headings a hair from pi, where the wrap decides the sign
    naive = np.array([math.atan2(a, b) for a, b in zip(y.tolist(), x.tolist())])
    for offset in range(9):
        got = atan2(y[offset:], x[offset:])
        assert got.tobytes() == naive[offset:].tobytes(), offset
    assert atan2(np.zeros((2, 3)), np.ones((2, 3))).shape == (2, 3)

"""Collision on hand-built boxes, and the legacy footprint (planning-metrics.md §4, §9)."""

import numpy as np
import pytest

from kept_lib.evaluation.collision import (
    ClipAgents,
    counted_hits,
    exact_collisions,
    footprint_block,
    footprint_cells,
    footprint_collides,
    grid_collisions,
    object_level_ratio,
    rasterize_boxes,
    trajectory_headings,
)
from kept_lib.evaluation.config import get_protocol
from kept_lib.evaluation.metrics import l2_per_step, score_protocol

UNIAD = get_protocol("uniad_noavg")
LEGACY = UNIAD.model_copy(update={"ego_box_center_ahead_m": 0.5})  # the LiDAR-origin footprint
VAD_LEGACY = get_protocol("vad_temavg").model_copy(update={"ego_box_center_ahead_m": 0.5})


def same_boxes(box, cat="vehicle.car"):
    return ClipAgents(tuple(np.array([box], float) for _ in range(6)), tuple(np.array([cat], object) for _ in range(6)))


def straight(speed):
    t = 0.5 * np.arange(1, 7)
    return np.stack([speed * t, np.zeros(6)], -1)[None]


def test_legacy_footprint_is_32_cells():
    assert footprint_block(LEGACY) == (-3, 4, -2, 1)
    rows, cols = footprint_cells((0.0, 0.0), LEGACY)
    assert len(rows) * len(cols) == 32
    np.testing.assert_allclose(rows * 0.5 - 50, [-1.5, -1, -0.5, 0, 0.5, 1, 1.5, 2.0])
    np.testing.assert_allclose(cols * 0.5 - 50, [-1.0, -0.5, 0.0, 0.5])


def test_our_footprint_offset():
    # centre 0.5 + 0.985793 m ahead of the rear axle: box spans [-0.556, 3.528] m -> cells -1..+6
    assert footprint_block(UNIAD) == (-1, 6, -2, 1)


def test_quantisation_probe():
    occ = rasterize_boxes(np.array([[4.0, 0.0, 0.0, 2.0, 2.0]]), LEGACY)
    r, c = np.nonzero(occ)
    assert (r.min(), r.max(), c.min(), c.max()) == (106, 110, 98, 102)
    occ6 = np.stack([occ] * 6)
    probe = lambda p, proto: footprint_collides(occ6, np.full((1, 6, 2), [p, 0.0]), proto)[0, 0]
    assert not probe(0.9, LEGACY) and probe(1.0, LEGACY)  # forward floor
    assert not probe(0.5, VAD_LEGACY) and probe(0.9, VAD_LEGACY)  # forward ceil


def test_head_on_collides_adjacent_lane_does_not():
    traj = straight(10.0)  # 5, 10, ..., 30 m
    gt_safe = np.zeros((1, 6, 2))  # GT: stays still, clear of both agents
    # oncoming car in our lane: 35, 30, 25, 20, 15, 10 m ahead at steps 1..6
    head_on = ClipAgents(tuple(np.array([[40.0 - 5.0 * t, 0.0, np.pi, 4.5, 1.9]]) for t in range(1, 7)),
                         tuple(np.array(["vehicle.car"], object) for _ in range(6)))
    adjacent = same_boxes([20.0, 3.5, 0.0, 4.5, 1.9])  # car in the next lane
    raw, g = grid_collisions({"m": traj}, gt_safe, [head_on], UNIAD)
    hits = counted_hits(raw["m"], g, np.ones((1, 6), bool))
    # ego spans [x - 0.556, x + 3.528]; the car [a - 2.25, a + 2.25]: they overlap only at step 4 (x = a = 20).
    # grid: ego rows 139..146, car rows round(135.5)=136 .. round(144.5)=144
    np.testing.assert_array_equal(hits[0], [False, False, False, True, False, False])
    raw, g = grid_collisions({"m": traj}, gt_safe, [adjacent], UNIAD)
    assert not raw["m"].any() and not g.any()
    ex, _ = exact_collisions({"m": traj}, gt_safe, [adjacent], UNIAD)
    assert not ex["m"].any()
    ex, _ = exact_collisions({"m": traj}, gt_safe, [head_on], UNIAD)
    np.testing.assert_array_equal(ex["m"][0], [False, False, False, True, False, False])


def test_gt_collision_is_excluded_but_sample_counts():
    agent = same_boxes([10.0, 0.0, 0.0, 4.0, 2.0])
    gt = np.full((1, 6, 2), [8.0, 0.0])  # the GT itself overlaps the agent at every step
    pred = gt.copy()
    pred[0, :, 1] = 0.5  # still colliding
    other = np.zeros((1, 6, 2))
    raw, g = grid_collisions({"pred": pred}, gt, [agent], UNIAD)
    assert raw["pred"].all() and g.all()
    valid = np.ones((1, 6), bool)
    hits = counted_hits(raw["pred"], g, valid)
    assert not hits.any()
    # two samples: the excluded one still counts in N
    agents = [agent, same_boxes([4.0, 0.0, 0.0, 2.0, 2.0])]
    preds = np.concatenate([pred, np.zeros((1, 6, 2))])
    gts = np.concatenate([gt, np.full((1, 6, 2), [-20.0, 0.0])])
    raw, g = grid_collisions({"p": preds}, gts, agents, UNIAD)
    hits = counted_hits(raw["p"], g, np.ones((2, 6), bool))
    s = score_protocol(l2_per_step(preds, gts), np.ones((2, 6), bool), UNIAD, hits)
    assert s["n_samples"] == 2 and s["Col_1s"] == pytest.approx(50.0)


def test_pedestrians_only_when_asked():
    ped = same_boxes([5.0, 0.0, 0.0, 0.6, 0.6], "human.pedestrian.adult")
    traj = np.full((1, 6, 2), [3.0, 0.0])
    gt = np.full((1, 6, 2), [-30.0, 0.0])
    raw, _ = grid_collisions({"m": traj}, gt, [ped], UNIAD)  # vehicles only
    assert not raw["m"].any()
    raw, _ = grid_collisions({"m": traj}, gt, [ped], UNIAD, include_pedestrians=True)
    assert raw["m"].all()


def test_headings_and_object_level_ratio():
    traj = np.array([[[1, 0], [1, 0.05], [1, 1], [1, 1], [0, 1], [0, 1]]], float)
    np.testing.assert_allclose(trajectory_headings(traj)[0], [0, 0, np.pi / 2, np.pi / 2, np.pi, np.pi])
    # two boxes per step, the ego (centred on its point) overlaps the car only at step 3 (x = 20)
    boxes = tuple(np.array([[20.0, 0, 0, 4, 2], [0.0, 30.0, 0, 4, 2]]) for _ in range(6))
    cats = tuple(np.array(["vehicle.car", "movable_object.barrier"], object) for _ in range(6))
    traj = straight(40 / 3)  # x = 6.67, 13.3, 20, 26.7, ...
    r = object_level_ratio(traj, [ClipAgents(boxes, cats)])
    # colliding boxes per step: 0, 0, 1, 0, 0, 0 -> cumulative / (2 per step)
    np.testing.assert_allclose(r, 100 * np.array([0, 0, 1, 1, 1, 1]) / (2 * np.arange(1, 7)))

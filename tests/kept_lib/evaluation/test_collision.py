"""Collision on hand-built boxes, and the legacy footprint (planning-metrics.md §4, §9)."""

import numpy as np
import pytest

from kept_lib.evaluation.collision import ClipAgents, counted_hits
from kept_lib.evaluation.collision_grid import (
    footprint_block,
    footprint_cells,
    footprint_collides,
    grid_collisions,
    rasterize_boxes,
)
from kept_lib.evaluation.collision_obb import obb_collisions, trajectory_headings
from kept_lib.evaluation.collision_object_level import object_level_ratio
from kept_lib.evaluation.config import get_protocol
from kept_lib.evaluation.metrics import l2_per_step, score_protocol

UNIAD = get_protocol("uniad_noavg_rear_axle")  # waypoints as ego-frame displacements
STP3 = get_protocol("stp3_temavg_rear_axle")  # grid centred on the rear axle, rows forward
STP3_BACKWARD_ROWS = STP3.model_copy(update={"grid_rows": "backward"})  # VAD's image rows on ST-P3's grid


def same_boxes(box, cat="vehicle.car"):
    return ClipAgents(tuple(np.array([box], float) for _ in range(6)), tuple(np.array([cat], object) for _ in range(6)))


def straight(speed):
    t = 0.5 * np.arange(1, 7)
    return np.stack([speed * t, np.zeros(6)], -1)[None]


def test_legacy_footprint_is_32_cells():
    for proto in (UNIAD, STP3, get_protocol("vad_temavg_rear_axle")):
        assert footprint_block(proto) == (-3, 4, -2, 1)
    rows, cols = footprint_cells((0.0, 0.0), STP3)
    assert len(rows) * len(cols) == 32
    np.testing.assert_allclose(rows * 0.5 - 50, [-1.5, -1, -0.5, 0, 0.5, 1, 1.5, 2.0])
    np.testing.assert_allclose(cols * 0.5 - 50, [-1.0, -0.5, 0.0, 0.5])


def test_footprint_leans_along_each_protocols_column_axis():
    # the block spans lateral cells -2..+1 along the column direction: ST-P3's columns grow to the left
    # (ego y), UniAD's to the right (LiDAR x), so the 1.0 m side is on the right for ST-P3, the left for UniAD
    occ = np.zeros((6, 200, 200), bool)
    assert footprint_cells((0.0, 0.0), STP3)[1].tolist() == [98, 99, 100, 101]
    assert footprint_cells((0.0, 0.0), UNIAD)[1].tolist() == [98, 99, 100, 101]
    # an agent 0.75 m to the ego's right (y = -0.75): cell col 98 in ST-P3 (y = -1.0 .. -0.5), col 101 in UniAD
    stp3_occ, uniad_occ = occ.copy(), occ.copy()
    stp3_occ[:, 99:103, 98] = True
    uniad_occ[:, 99:103, 101] = True
    still = np.zeros((1, 6, 2))
    assert footprint_collides(stp3_occ, still, STP3).all() and footprint_collides(uniad_occ, still, UNIAD).all()
    right_box = same_boxes([0.5, -1.6, 0.0, 2.0, 1.0])  # spans y -2.1 .. -1.1: inside 1.0 m only on ST-P3's side
    hit_stp3 = grid_collisions({"m": still}, still, [right_box], STP3)[0]["m"]
    hit_uniad = grid_collisions({"m": still}, still, [right_box], UNIAD)[0]["m"]
    assert hit_stp3.all() and not hit_uniad.any()


def test_quantisation_probe():
    occ = rasterize_boxes(np.array([[4.0, 0.0, 0.0, 2.0, 2.0]]), STP3)
    r, c = np.nonzero(occ)
    assert (r.min(), r.max(), c.min(), c.max()) == (106, 110, 98, 102)
    occ6 = np.stack([occ] * 6)
    probe = lambda p, proto: footprint_collides(np.stack([rasterize_boxes(np.array([[4.0, 0.0, 0.0, 2.0, 2.0]]), proto)] * 6),
                                                np.full((1, 6, 2), [p, 0.0]), proto)[0, 0]  # noqa: E731
    assert footprint_collides(occ6, np.full((1, 6, 2), [1.0, 0.0]), STP3)[0, 0]
    assert not probe(0.9, STP3) and probe(1.0, STP3)  # forward floor
    assert not probe(0.5, STP3_BACKWARD_ROWS) and probe(0.9, STP3_BACKWARD_ROWS)  # backward rows: forward ceil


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
    # UniAD grid (centred on the LiDAR, 0.986 m ahead): ego rows 137..144, car rows round(133.53)=134 .. round(142.53)=143
    np.testing.assert_array_equal(hits[0], [False, False, False, True, False, False])
    raw, g = grid_collisions({"m": traj}, gt_safe, [adjacent], UNIAD)
    assert not raw["m"].any() and not g.any()
    ex, _ = obb_collisions({"m": traj}, gt_safe, [adjacent], UNIAD)
    assert not ex["m"].any()
    ex, _ = obb_collisions({"m": traj}, gt_safe, [head_on], UNIAD)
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


def test_kept_obb_touching_is_not_a_collision():
    # a 2 m wide ego (exact in binary) at x = 10 heading 0; an agent whose edge lies exactly on y = 1.0
    proto = UNIAD.model_copy(update={"ego_width_m": 2.0})
    traj = np.full((1, 6, 2), [10.0, 0.0])
    far_gt = np.full((1, 6, 2), [-30.0, 0.0])
    touching = same_boxes([11.5, 2.0, 0.0, 2.0, 2.0])
    overlapping = same_boxes([11.5, 1.99, 0.0, 2.0, 2.0])
    assert not obb_collisions({"m": traj}, far_gt, [touching], proto)[0]["m"].any()
    assert obb_collisions({"m": traj}, far_gt, [overlapping], proto)[0]["m"].all()


def test_kept_obb_box_sits_ahead_of_the_rear_axle():
    # centred 0.985793 + 0.5 m ahead of the point: spans x in [9.444, 13.528] at x = 10 (heading 0)
    traj = np.full((1, 6, 2), [10.0, 0.0])
    far_gt = np.full((1, 6, 2), [-30.0, 0.0])
    ahead = same_boxes([13.3, 0.0, 0.0, 0.4, 1.0])  # x in [13.1, 13.5]: only the offset box reaches it
    behind = same_boxes([8.6, 0.0, 0.0, 1.0, 1.0])  # x in [8.1, 9.1]: only a box centred on the point reaches it
    assert obb_collisions({"m": traj}, far_gt, [ahead], UNIAD)[0]["m"].all()
    assert not obb_collisions({"m": traj}, far_gt, [behind], UNIAD)[0]["m"].any()


def test_off_grid_footprint_is_clipped_onto_the_border():
    # 60 m ahead is off the ±50 m grid: the footprint lands on the outermost forward row (VAD's image row 0,
    # the others' row 199), which a box straddling the border occupies
    border_box = same_boxes([50.5, 0.0, 0.0, 2.0, 2.0])
    traj = np.full((1, 6, 2), [60.0, 0.0])
    gt = np.zeros((1, 6, 2))
    for proto in (UNIAD, STP3, get_protocol("vad_temavg_rear_axle")):
        raw, g = grid_collisions({"m": traj}, gt, [border_box], proto)
        assert raw["m"].all() and not g.any(), proto.name


def test_missing_gt_steps_never_count():
    agent = same_boxes([4.0, 0.0, 0.0, 2.0, 2.0])
    pred = np.full((1, 6, 2), [3.0, 0.0])  # collides at every step
    gt = np.full((1, 6, 2), [-30.0, 0.0])
    valid = np.array([[True, True, True, False, False, False]])
    gt[~valid] = np.nan  # our clips: no GT past the scene end
    raw, g = grid_collisions({"p": pred}, gt, [agent], UNIAD)
    assert raw["p"].all() and not g.any()
    np.testing.assert_array_equal(counted_hits(raw["p"], g, valid), valid)

"""The three grid protocols against numpy re-implementations of the official code (tests/.../oracles/).

Random scenes (seeded) are built in our t0 ego frame (x forward, y left, rear-axle origin) and handed to
each oracle in its own frame by the documented mapping (docs/evaluation.md §Conventions):

- an agent box (x, y, yaw) -> LiDAR frame (x_r, y_f, yaw_r) = (-y, x - d, yaw + π/2), d = ``lidar_ahead_m``
  (UniAD, VAD); ST-P3's grid is the ego frame itself;
- a waypoint is a displacement: (x_r, y_f) = (-p_y, p_x) for all three (the LiDAR origin moves with the ego).

Every sample-step is compared (raw GT-excluded hits), then the per-step means and the 1/2/3 s numbers
with each official reduction and denominator. The scenes include boxes beside the footprint on both sides
and touching its edges, GT that collides, trajectories leaving the grid next to boxes on its border,
non-vehicle classes, and (UniAD) partial futures with boxes at the missing steps.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from oracles import stp3 as stp3_oracle
from oracles import uniad as uniad_oracle
from oracles import vad as vad_oracle
from oracles.skimage_polygon import polygon

from kept_lib.evaluation.collision import ClipAgents, counted_hits
from kept_lib.evaluation.collision_grid import footprint_block, footprint_cells, grid_collisions
from kept_lib.evaluation.config import get_protocol
from kept_lib.evaluation.metrics import l2_per_step, per_step_mean, sample_filter_mask, score_protocol

N_FAST = 400  # every commit: each protocol on these
N_FULL = 3000  # the acceptance run (marked slow): all three protocols, every sample-step
T = 6
CATEGORIES = np.array([
    "vehicle.car", "vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "vehicle.bus.bendy", "vehicle.trailer",
    "vehicle.construction", "vehicle.motorcycle", "vehicle.bicycle", "vehicle.emergency.ambulance",
    "vehicle.emergency.police", "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.stroller",
    "human.pedestrian.wheelchair", "movable_object.barrier", "movable_object.trafficcone", "animal",
], dtype=object)


def _scenes(n: int, seed: int):
    """n random scenes: pred, gt [n, 6, 2] (ego frame; gt NaN where invalid), valid [n, 6], ClipAgents."""
    rng = np.random.default_rng(seed)
    t = 0.5 * np.arange(1, T + 1)
    speed = rng.uniform(0, 16, n)[:, None]
    curv = rng.normal(0, 0.04, n)[:, None]
    heading = curv * speed * t
    gt = np.stack([np.cumsum(0.5 * speed * np.cos(heading), 1), np.cumsum(0.5 * speed * np.sin(heading), 1)], -1)
    gt += rng.normal(0, 0.3, (n, 1, 2)) * (rng.random((n, 1, 1)) < 0.3)  # some GT start off the lane centre
    scale = rng.choice([0.05, 0.3, 1.0, 3.0], n)[:, None, None]
    pred = gt + rng.normal(0, 1, (n, T, 2)) * scale * np.sqrt(t)[None, :, None]
    # trajectories leaving the grid (|u| > 50 m) forward, backward or sideways
    far = rng.random(n) < 0.08
    direction = rng.choice([[1, 0], [-1, 0], [0, 1], [0, -1]], n)
    reach = rng.uniform(40, 75, n)[:, None, None]
    pred = np.where(far[:, None, None], direction[:, None, :] * reach * (t / 3.0)[None, :, None], pred)
    # partial futures: the GT ends after k steps
    valid = np.ones((n, T), bool)
    partial = rng.random(n) < 0.15
    ends = rng.integers(1, T, n)
    valid[partial] = np.arange(T)[None, :] < ends[partial, None]
    gt = np.where(valid[..., None], gt, np.nan)

    # up to K boxes per step, drawn all at once; kind: beside the footprint / on the grid border / anywhere
    K = 4
    shape = (n, T, K)
    present = np.arange(K)[None, None, :] < rng.integers(0, K, (n, T))[..., None]
    kind = rng.random(shape)
    length, width = rng.uniform(0.5, 6.0, shape), rng.uniform(0.5, 2.6, shape)
    yaw = np.where(rng.random(shape) < 0.5, rng.choice([0.0, np.pi / 2], shape), rng.uniform(-np.pi, np.pi, shape))
    on_pred = (kind < 0.45) | ~valid[..., None]
    anchor = np.where(on_pred[..., None], pred[:, :, None, :], np.nan_to_num(gt)[:, :, None, :])  # [n, T, K, 2]
    # beside the footprint on both sides, edges near its boundary (it spans about -0.6 .. +3.5 m, ±0.9 m)
    beside = anchor + np.stack([1.486 + rng.uniform(-4.5, 6.5, shape),
                                rng.choice([-1, 1], shape) * rng.uniform(0.0, 2.8, shape)], -1)
    u = rng.choice([-1, 1], shape) * rng.uniform(48.5, 51.5, shape)
    v = rng.uniform(-55, 55, shape)
    border = np.where((rng.random(shape) < 0.5)[..., None], np.stack([u, v], -1), np.stack([v, u], -1))
    anywhere = rng.uniform(-55, 55, shape + (2,))
    centre = np.where((kind < 0.7)[..., None], beside, np.where((kind < 0.8)[..., None], border, anywhere))
    box = np.concatenate([centre, yaw[..., None], length[..., None], width[..., None]], -1)  # [n, T, K, 5]
    cats = rng.choice(CATEGORIES, shape)
    # trajectories that leave the grid: a box on the border where the clipped footprint lands
    edge = np.clip(pred, -49.6, 49.6) + np.stack([rng.uniform(-1, 2, (n, T)), rng.uniform(-1, 1, (n, T))], -1)
    edge_box = np.concatenate([edge, np.zeros((n, T, 1)), np.full((n, T, 1), 3.0), np.full((n, T, 1), 2.0)], -1)
    with_edge = far[:, None] & (rng.random((n, T)) < 0.7)
    agents = []
    for i in range(n):
        boxes, names = [], []
        for s in range(T):
            b, c = box[i, s][present[i, s]], cats[i, s][present[i, s]]
            if with_edge[i, s]:
                b, c = np.concatenate([b, edge_box[i, s][None]]), np.append(c, "vehicle.car")
            boxes.append(b)
            names.append(c)
        agents.append(ClipAgents(tuple(boxes), tuple(names)))
    return pred, gt, valid, agents


@pytest.fixture(scope="module")
def scenes():
    return _scenes(N_FAST, seed=20261217)


def to_lidar_points(p: np.ndarray) -> np.ndarray:
    """Ego-frame displacements [..., 2] (forward, left) -> LiDAR (x right, y forward)."""
    return np.stack([-p[..., 1], p[..., 0]], -1)


def to_lidar_boxes(b: np.ndarray, lidar_ahead: float) -> np.ndarray:
    """Ego-frame boxes [M, 5] -> t0 LiDAR frame boxes [M, 5] (rigid transform: translate, rotate 90°)."""
    return np.stack([-b[:, 1], b[:, 0] - lidar_ahead, b[:, 2] + np.pi / 2, b[:, 3], b[:, 4]], -1)


def ours(pred, gt, valid, agents, proto):
    """Our counted hits [N, 6] and the protocol's scores."""
    raw, g = grid_collisions({"pred": pred}, gt, agents, proto)
    hit = counted_hits(raw["pred"], g, valid)
    return hit, score_protocol(l2_per_step(pred, gt, valid), valid, proto, hit)


def test_footprint_block_is_skimage_polygon_of_the_legacy_box():
    ego = np.array([[-4.084 / 2 + 0.5, 1.85 / 2], [4.084 / 2 + 0.5, 1.85 / 2],
                    [4.084 / 2 + 0.5, -1.85 / 2], [-4.084 / 2 + 0.5, -1.85 / 2]])
    idx = (ego + 49.75) / 0.5
    rr, cc = polygon(idx[:, 0], idx[:, 1])
    lo_f, hi_f, lo_l, hi_l = footprint_block(get_protocol("uniad_noavg_rear_axle"))
    assert len(rr) == 32
    assert (rr.min() - 100, rr.max() - 100, cc.min() - 100, cc.max() - 100) == (lo_f, hi_f, lo_l, hi_l)


def check_uniad_noavg(scenes, min_hits: int) -> None:
    pred, gt, valid, agents = scenes
    proto = get_protocol("uniad_noavg_rear_axle")
    hit, s = ours(pred, gt, valid, agents, proto)

    metric = uniad_oracle.PlanningMetric(n_future=T)
    official = np.zeros((len(pred), T), bool)
    for i, a in enumerate(agents):
        boxes = [to_lidar_boxes(a.boxes[t], proto.lidar_ahead_m) if valid[i, t] else None for t in range(T)]
        seg = uniad_oracle.occupancy_label(boxes, a.categories)
        gt_lidar = np.where(valid[i, :, None], to_lidar_points(np.nan_to_num(gt[i])), 0.0)  # label: 0 past the end
        mask = np.repeat(valid[i, :, None], 2, -1).astype(np.float64)
        official[i] = metric.update(to_lidar_points(pred[i])[None], gt_lidar[None], mask[None], seg[None]) > 0
    mismatch = np.argwhere(hit != official)
    assert not len(mismatch), f"{len(mismatch)} sample-steps differ, first (sample, step) {mismatch[:5].tolist()}"
    assert min_hits < official.sum() < 0.5 * official.size  # the scenes exercise hits and misses

    res = metric.compute()
    np.testing.assert_allclose(per_step_mean(hit.astype(float), valid), res["obj_box_col"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(per_step_mean(l2_per_step(pred, gt, valid), valid), res["L2"], rtol=1e-12)
    assert s["n_samples"] == metric.total
    for k, (col, l2) in enumerate(zip(uniad_oracle.horizon_scores(res["obj_box_col"]),
                                      uniad_oracle.horizon_scores(res["L2"])), start=1):
        assert s[f"Col_{k}s"] == pytest.approx(100 * col, abs=1e-10)
        assert s[f"L2_{k}s"] == pytest.approx(l2, rel=1e-12)


def check_vad_temavg(scenes, min_hits: int) -> None:
    pred, gt, valid, agents = scenes
    proto = get_protocol("vad_temavg_rear_axle")
    hit, s = ours(pred, gt, valid, agents, proto)
    keep = sample_filter_mask(valid, proto.sample_filter)

    metric = vad_oracle.PlanningMetric()
    per_sample, official = [], np.zeros((len(pred), T), bool)
    for i, a in enumerate(agents):
        fut_valid = bool(valid[i].all())
        if not fut_valid:  # VAD scores these as zeros and leaves them out of the average
            per_sample.append(vad_oracle.compute_planner_metric_stp3(metric, None, None, None, False)[0])
            continue
        occ = metric.get_label([to_lidar_boxes(b, proto.lidar_ahead_m) for b in a.boxes], a.categories)
        p, g = to_lidar_points(pred[i])[None], to_lidar_points(gt[i])[None]
        numbers, counts = vad_oracle.compute_planner_metric_stp3(metric, p, g, occ[None], True)
        per_sample.append(numbers)
        official[i] = counts > 0
    mismatch = np.argwhere(hit[keep] != official[keep])
    assert not len(mismatch), f"{len(mismatch)} sample-steps differ, first {mismatch[:5].tolist()}"
    assert min_hits < official.sum()

    avg = vad_oracle.dataset_average(per_sample)
    assert s["n_samples"] == int(keep.sum())
    for k in (1, 2, 3):
        assert s[f"Col_{k}s"] == pytest.approx(100 * avg[f"plan_obj_box_col_{k}s"], abs=1e-10)
        assert s[f"L2_{k}s"] == pytest.approx(avg[f"plan_L2_{k}s"], rel=1e-12)


def check_stp3_temavg(scenes, min_hits: int) -> None:
    pred, gt, valid, agents = scenes
    proto = get_protocol("stp3_temavg_rear_axle")
    hit, s = ours(pred, gt, valid, agents, proto)
    keep = sample_filter_mask(valid, proto.sample_filter)

    metrics = {k: stp3_oracle.PlanningMetric(n_future=2 * k) for k in (1, 2, 3)}
    official = np.zeros((len(pred), T), bool)
    for i in np.flatnonzero(keep):  # ST-P3's dataset only has samples with 6 future frames
        occ = stp3_oracle.get_label(agents[i].boxes, agents[i].categories)
        traj = to_lidar_points(pred[i])[None]
        gt_traj = np.concatenate([np.zeros((1, 1, 2)), to_lidar_points(gt[i])[None]], 1)  # index 0: present
        for k, m in metrics.items():
            n = 2 * k
            counts = m.update(traj[:, :n], gt_traj[:, 1:n + 1], occ[None, :n])
            official[i, :n] |= counts > 0
    mismatch = np.argwhere(hit[keep] != official[keep])
    assert not len(mismatch), f"{len(mismatch)} sample-steps differ, first {mismatch[:5].tolist()}"
    assert min_hits < official.sum()

    for k, m in metrics.items():
        res = m.compute()  # evaluate.py reports value.mean() over the 2k steps
        assert s[f"Col_{k}s"] == pytest.approx(100 * res["obj_box_col"].mean(), abs=1e-10)
        assert s[f"L2_{k}s"] == pytest.approx(res["L2"].mean(), rel=1e-12)
        assert m.total == s["n_samples"]


def test_protocols_disagree_where_their_conventions_differ(scenes):
    """The three grids are not interchangeable on these scenes: lateral axis, origin and rounding matter."""
    pred, gt, valid, agents = scenes
    keep = valid.all(1)
    hits = {name: ours(pred, gt, valid, agents, get_protocol(name + "_rear_axle"))[0][keep]
            for name in ("uniad_noavg", "vad_temavg", "stp3_temavg")}
    assert (hits["uniad_noavg"] != hits["stp3_temavg"]).sum() > 10
    assert (hits["uniad_noavg"] != hits["vad_temavg"]).sum() > 5


def test_uniad_noavg_equals_official_every_sample_step(scenes):
    check_uniad_noavg(scenes, min_hits=20)


def test_vad_temavg_equals_official_every_sample_step(scenes):
    check_vad_temavg(scenes, min_hits=20)


def test_stp3_temavg_equals_official_every_sample_step(scenes):
    check_stp3_temavg(scenes, min_hits=20)


@pytest.mark.slow
@pytest.mark.timeout(1500)  # about 40 s on an idle 2-core machine, 250 s on a loaded one
def test_all_protocols_equal_official_on_3000_scenes():
    full = _scenes(N_FULL, seed=3000)
    check_uniad_noavg(full, min_hits=150)
    check_vad_temavg(full, min_hits=150)
    check_stp3_temavg(full, min_hits=150)


# ------------------------------------------------------------------- adversarial: union fill, cell boundaries

CHECKS = {"uniad_noavg": check_uniad_noavg, "vad_temavg": check_vad_temavg, "stp3_temavg": check_stp3_temavg}  # rear-axle variants


def _two_trucks_scene():
    """Two 10 m x 4 m trucks at x = 8.0 and 8.5 m (overlapping); the first clip's waypoint is at (6, 0), inside
    both, at every step, the other two clips plan far from them."""
    trucks = np.array([[8.0, 0.0, 0.0, 10.0, 4.0], [8.5, 0.0, 0.0, 10.0, 4.0]])
    pred = np.concatenate([np.tile([6.0, 0.0], (1, T, 1)), np.tile([-30.0, -30.0], (2, T, 1))])
    gt = np.tile([-30.0, 30.0], (3, T, 1))  # far from both: the GT is collision-free
    agents = [ClipAgents(tuple(trucks.copy() for _ in range(T)), tuple(np.array(["vehicle.truck"] * 2, object)
                                                                       for _ in range(T)))] * 3
    return pred, gt, np.ones((3, T), bool), agents


@pytest.mark.parametrize("name", list(CHECKS))
def test_overlapping_boxes_fill_their_union_as_the_official_code(name):
    pred, gt, valid, agents = _two_trucks_scene()
    hit, _ = ours(pred, gt, valid, agents, get_protocol(name + "_rear_axle"))
    assert hit[0].all() and not hit[1:].any()  # the official codes (one fillPoly call per box): a hit at every step
    CHECKS[name]((pred, gt, valid, agents), min_hits=T - 1)
    # the scene separates the two fill rules: one call with both polygons (even-odd) leaves the waypoint's
    # cells empty, which is what the single-call version reported
    occ = np.zeros((200, 200), np.uint8)
    polys = [np.round((uniad_oracle.box_corners(to_lidar_boxes(agents[0].boxes[0], 0.985793)) + 50) / 0.5)
             .astype(np.int32)[k] for k in range(2)]
    cv2.fillPoly(occ, polys, 1)
    assert not occ[100 + 12 - 2:100 + 12 + 2, 100].any()  # rows around y_lidar = 6 - 0.986 m, x_lidar = 0


def _boundary_scenes(n: int, seed: int):
    """Random scenes whose waypoints sit on 0.5 m cell boundaries, exactly or 1 ulp either side."""
    pred, gt, valid, agents = _scenes(n, seed)
    rng = np.random.default_rng(seed + 1)

    def snap(p):
        q = np.round(p * 2.0) / 2.0
        side = rng.integers(-1, 2, q.shape)  # -1: 1 ulp below, 0: on it, +1: 1 ulp above
        return np.where(side < 0, np.nextafter(q, -np.inf), np.where(side > 0, np.nextafter(q, np.inf), q))

    return snap(pred), np.where(valid[..., None], snap(np.nan_to_num(gt)), np.nan), valid, agents


def test_footprint_of_a_point_one_ulp_below_a_boundary_is_the_official_one():
    """x = 7.999999999999999: the official code adds the block's row to x / 0.5 first (112.99999999999999
    rounds to 113.0) and truncates after; flooring first would give rows 112..119."""
    rows, _ = footprint_cells([7.999999999999999, 0.0], get_protocol("uniad_noavg_rear_axle"))
    assert (rows.min(), rows.max()) == (113, 120)
    rows_on, _ = footprint_cells([8.0, 0.0], get_protocol("uniad_noavg_rear_axle"))
    assert (rows_on.min(), rows_on.max()) == (113, 120)


@pytest.mark.parametrize("name", list(CHECKS))
def test_points_one_ulp_off_cell_boundaries_equal_official_every_sample_step(name):
    scenes = _boundary_scenes(300, seed=34)
    pred = scenes[0]
    on_boundary = np.abs(pred * 2.0 - np.round(pred * 2.0)) > 0  # the 1-ulp-off coordinates
    assert on_boundary.mean() > 0.5
    CHECKS[name](scenes, min_hits=10)

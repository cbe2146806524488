"""The named protocols and the KEPT authors' protocol against the official logic on nuScenes-format dataroots.

The scenes (``official_scenes.py``) are built as real nuScenes data is: 3-D ego poses, each sample's own
tilted LIDAR_TOP calibration, turning trajectories, overlapping yaw-only boxes. The official side reads the
tables through the devkit as the official converters do (written from their logic, not copied):

- GT points: the future LIDAR_TOP origin ``global_from_ego · ego_from_sensor`` of each future sample moved into
  the t0 sensor frame (VAD ``get_global_sensor_pose``, ST-P3 ``get_gt_trajectory``, UniAD's sdc box);
- boxes: a devkit ``Box`` moved into the t0 ego frame and then the t0 LIDAR_TOP frame (UniAD, VAD: centre xy,
  ``orientation.yaw_pitch_roll[0]``) or into the t0 ego frame turned by the ego yaw only (ST-P3's
  ``_get_top_lidar_pose``);
- the planner's output is a LiDAR-frame trajectory; the project receives it as rear-axle waypoints
  (``lidar_to_ego``) and carries it back with ``ego_to_lidar``.

The project side is its own clips extraction on the devkit-loaded tables, its eval-agents and clip columns,
and ``score_methods``. Every sample-step is compared, then the 1/2/3 s numbers. The authors' protocol is
compared with their ``eval_L2.py`` and ``eval_collision.py`` (``--ignore-z`` and the height test).
"""

from __future__ import annotations

import math
from functools import cached_property

import numpy as np
import pytest
from official_scenes import VERSION, build_official_dataroot
from oracles import stp3 as stp3_oracle
from oracles import uniad as uniad_oracle
from oracles import vad as vad_oracle
from pyquaternion import Quaternion

from kept_lib.engine.stage_api import ArtifactView
from kept_lib.evaluation import data as D
from kept_lib.evaluation.collision import counted_hits
from kept_lib.evaluation.config import get_protocol
from kept_lib.evaluation.planner_frames import ego_to_lidar, lidar_to_ego
from kept_lib.evaluation.metrics import HORIZONS_S
from kept_lib.evaluation.scoring import score_methods

T = 6


def _matrix(translation, rotation) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = Quaternion(rotation).rotation_matrix, translation
    return m


class Official:
    """The official converters' reads of one dataroot (devkit ``NuScenes``)."""

    def __init__(self, nusc):
        self.nusc = nusc
        self._boxes: dict[tuple[str, str, str], tuple[np.ndarray, np.ndarray]] = {}  # each read once per module

    def lidar_records(self, sample_token: str):
        sd = self.nusc.get("sample_data", self.nusc.get("sample", sample_token)["data"]["LIDAR_TOP"])
        return self.nusc.get("ego_pose", sd["ego_pose_token"]), self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])

    def sensor_pose(self, sample_token: str) -> np.ndarray:
        """global_from_ego · ego_from_sensor (VAD's get_global_sensor_pose, ST-P3's get_global_pose)."""
        ep, cs = self.lidar_records(sample_token)
        return _matrix(ep["translation"], ep["rotation"]) @ _matrix(cs["translation"], cs["rotation"])

    def future(self, sample_token: str) -> list[str]:
        out, cur = [], self.nusc.get("sample", sample_token)
        while cur["next"] and len(out) < T:
            cur = self.nusc.get("sample", cur["next"])
            out.append(cur["token"])
        return out

    def gt_lidar(self, sample_token: str) -> np.ndarray:
        """[6, 2] future LIDAR_TOP origins in the t0 sensor frame."""
        inv = np.linalg.inv(self.sensor_pose(sample_token))
        return np.array([(inv @ self.sensor_pose(t))[:2, 3] for t in self.future(sample_token)])

    def gt_uniad(self, sample_token: str) -> np.ndarray:
        """[6, 2] UniAD's sdc_planning (x, y): its pseudo ego box (4.08 x 1.73 x 1.56, centred on the future
        sensor origin, turned to its bottom centre as mmdet3d does for a (0.5, 0.5, 0.5) origin) rotated and
        translated future sensor -> future ego -> world -> t0 ego -> t0 sensor."""
        ep0, cs0 = self.lidar_records(sample_token)
        bottom = np.array([0.0, 0.0, 0.0 - 1.56 / 2])
        out = []
        for t in self.future(sample_token):
            ep, cs = self.lidar_records(t)
            p = Quaternion(cs["rotation"]).rotation_matrix @ bottom + cs["translation"]
            p = Quaternion(ep["rotation"]).rotation_matrix @ p + ep["translation"]
            p = np.linalg.inv(Quaternion(ep0["rotation"]).rotation_matrix) @ (p - ep0["translation"])
            p = np.linalg.inv(Quaternion(cs0["rotation"]).rotation_matrix) @ (p - cs0["translation"])
            out.append(p[:2])
        return np.array(out)

    def gt_rear_axle(self, sample_token: str) -> np.ndarray:
        """[6, 2] eval_L2.py's GT: the future LIDAR_TOP ego pose in the t0 ego frame (R_g2e(t0)·(t_i − t0))."""
        ep0, _ = self.lidar_records(sample_token)
        r = Quaternion(ep0["rotation"]).rotation_matrix.T
        return np.array([(r @ (np.array(self.lidar_records(t)[0]["translation"]) - ep0["translation"]))[:2]
                         for t in self.future(sample_token)])

    def boxes(self, sample_token: str, at: str, frame: str):
        """Boxes (x, y, yaw, length, width) and categories of sample ``at`` in ``sample_token``'s t0 ``frame``."""
        if (sample_token, at, frame) not in self._boxes:
            self._boxes[(sample_token, at, frame)] = self._read_boxes(sample_token, at, frame)
        return self._boxes[(sample_token, at, frame)]

    def _read_boxes(self, sample_token: str, at: str, frame: str):
        from nuscenes.utils.data_classes import Box

        ep, cs = self.lidar_records(sample_token)
        out, cats = [], []
        for tok in self.nusc.get("sample", at)["anns"]:
            ann = self.nusc.get("sample_annotation", tok)
            box = Box(ann["translation"], ann["size"], Quaternion(ann["rotation"]))
            box.translate(-np.array(ep["translation"]))
            if frame == "level":  # ST-P3: the ego yaw only
                yaw = Quaternion(ep["rotation"]).yaw_pitch_roll[0]
                box.rotate(Quaternion(scalar=math.cos(yaw / 2), vector=[0, 0, math.sin(yaw / 2)]).inverse)
            else:
                box.rotate(Quaternion(ep["rotation"]).inverse)
                box.translate(-np.array(cs["translation"]))
                box.rotate(Quaternion(cs["rotation"]).inverse)
            out.append([box.center[0], box.center[1], box.orientation.yaw_pitch_roll[0], box.wlh[1], box.wlh[0]])
            cats.append(ann["category_name"])
        return np.array(out).reshape(-1, 5), np.array(cats, object)


class Clips(ArtifactView):
    """The clips artifact with its eval agents and LiDAR frames read once for the whole module."""

    @cached_property
    def agents(self):
        return D.load_agents(self, self.ids)

    @cached_property
    def lidar(self):
        return D.load_lidar_frames(self, "test", self.ids, self.valid)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(devkit NuScenes, the clips artifact view, clip ids, sample tokens, GT, valid) of 24 official-style scenes."""
    from nuscenes.nuscenes import NuScenes

    from kept_lib.clips.config import ClipsConfig
    from kept_lib.clips.extract import extract_clips, write_clips

    root = build_official_dataroot(tmp_path_factory.mktemp("official"), n_scenes=24, seed=34)
    nusc = NuScenes(VERSION, str(root), verbose=False)
    subsets = {"encoder": [], "finetune": [], "kb": [], "val": [], "test": [f"scene-{s:04d}" for s in range(24)]}
    result = extract_clips(nusc, subsets, ClipsConfig(on_missing_image="ignore", eval_agents_subsets=["test"],
                                                      vqa_subsets=[]), dataroot=root)
    out = tmp_path_factory.mktemp("clips")
    write_clips(result, out)
    view = Clips("clips", "official", out, {})
    clips = D.load_clips(view, "test")
    ids = clips["clip_id"].tolist()
    gt, valid = D.gt_arrays(clips, "test.parquet")
    tokens = [c.split("/")[1] for c in ids]
    object.__setattr__(view, "ids", ids)  # what the cached properties read (the view is a frozen dataclass)
    object.__setattr__(view, "valid", valid)
    return Official(nusc), view, ids, tokens, gt, valid


def _planner_outputs(official: Official, tokens, seed: int) -> np.ndarray:
    """[N, 6, 2] LiDAR-frame plans: the GT plus noise of several sizes, some far off, some standing still."""
    rng = np.random.default_rng(seed)
    gt = np.stack([official.gt_lidar(t) for t in tokens])
    n = len(gt)
    scale = rng.choice([0.05, 0.3, 1.0, 2.5], n)[:, None, None]
    pred = gt + rng.normal(0, 1, gt.shape) * scale * np.sqrt(np.arange(1, T + 1))[None, :, None] / 2
    still = rng.random(n) < 0.05
    pred[still] = 0.0
    return pred


@pytest.fixture(scope="module")
def scored(world):
    """Our scores of the planner outputs under every protocol, with the oracle inputs."""
    official, view, ids, tokens, gt, valid = world
    lidar = view.lidar
    # A LiDAR-frame plan reaches the project as rear-axle waypoints (``lidar_to_ego``). A few of these noisy
    # plans (their first chord short or backwards) are no LiDAR image of any rear-axle path under the
    # heading-from-chords rule; they are replaced by the nearest that is, so both sides score one plan.
    raw = _planner_outputs(official, tokens, seed=7)
    pred_ego = np.stack([lidar_to_ego(p, lidar[0][i], lidar[1][i]) for i, p in enumerate(raw)])
    pred_lidar = np.stack([ego_to_lidar(p, lidar[0][i], lidar[1][i]) for i, p in enumerate(pred_ego)])
    assert (np.abs(pred_lidar - raw).max(axis=(1, 2)) < 1e-9).mean() > 0.9
    names = ["uniad_noavg", "vad_temavg", "stp3_temavg", "kept_authors", "kept_authors_z"]
    agents = view.agents
    scores = score_methods({"pred": pred_ego}, gt, valid, agents, [get_protocol(n) for n in names], exact=False,
                           lidar=lidar)
    return pred_lidar, pred_ego, scores, {r["protocol"]: r for r in scores["rows"]}


def _ours_hits(scores, name, valid):
    raw, g = scores["grid"][(name, "pred")]
    return counted_hits(raw, g, valid)


def test_clip_columns_carry_the_official_points(world):
    official, view, ids, tokens, gt, valid = world
    lidar = view.lidar
    ref = np.stack([official.gt_lidar(t) for t in tokens])
    np.testing.assert_allclose(lidar[2]["future_lidar_origin"], ref, rtol=0, atol=1e-9)
    uniad = np.stack([official.gt_uniad(t) for t in tokens])
    np.testing.assert_allclose(lidar[2]["uniad_sdc_box"], uniad, rtol=0, atol=1e-9)
    assert np.abs(uniad - ref).max() > 1e-3  # the tilt between the sensor frames moves UniAD's point off the origin
    np.testing.assert_allclose(gt, np.stack([official.gt_rear_axle(t) for t in tokens]), rtol=0, atol=1e-9)
    # the future LiDAR origin is not the rear-axle waypoint used as a displacement (the rear-axle variants'
    # point): in these turns and with these calibrations they differ by up to d·|(cos ψ − 1, sin ψ)|
    displacement = np.stack([-gt[..., 1], gt[..., 0]], -1)
    assert np.abs(ref - displacement).max() > 0.1


def test_eval_agents_carry_the_official_boxes(world):
    official, view, ids, tokens, gt, valid = world
    agents = view.agents
    for i in range(0, len(ids), 7):
        fut = official.future(tokens[i])
        for t in range(T):
            for frame, ours in (("lidar", agents[i].lidar_boxes[t]), ("level", agents[i].level_boxes[t])):
                ref, cats = official.boxes(tokens[i], fut[t], frame)
                order = np.lexsort(ref[:, :2].T)
                mine = ours[np.lexsort(ours[:, :2].T)]
                np.testing.assert_allclose(mine[:, :2], ref[order, :2], rtol=0, atol=1e-9)
                d = (mine[:, 2] - ref[order, 2] + np.pi) % (2 * np.pi) - np.pi
                assert np.abs(d).max() < 1e-9, (frame, d)


def official_uniad(official: Official, tokens, pred_lidar):
    """UniAD's per-sample-step hits [N, 6] and its PlanningMetric after every sample."""
    metric = uniad_oracle.PlanningMetric(n_future=T)
    hits = np.zeros((len(tokens), T), bool)
    for i, tok in enumerate(tokens):
        boxes, cats = zip(*[official.boxes(tok, f, "lidar") for f in official.future(tok)])
        seg = uniad_oracle.occupancy_label(list(boxes), list(cats))
        hits[i] = metric.update(pred_lidar[i][None], official.gt_uniad(tok)[None], np.ones((1, T, 2)), seg[None]) > 0
    return hits, metric


def official_vad(official: Official, tokens, pred_lidar):
    """VAD's hits [N, 6] and its per-sample numbers."""
    metric = vad_oracle.PlanningMetric()
    hits, per_sample = np.zeros((len(tokens), T), bool), []
    for i, tok in enumerate(tokens):
        boxes, cats = zip(*[official.boxes(tok, f, "lidar") for f in official.future(tok)])
        occ = metric.get_label(list(boxes), list(cats))
        numbers, counts = vad_oracle.compute_planner_metric_stp3(metric, pred_lidar[i][None],
                                                                 official.gt_lidar(tok)[None], occ[None], True)
        per_sample.append(numbers)
        hits[i] = counts > 0
    return hits, per_sample


def official_stp3(official: Official, tokens, pred_lidar):
    """ST-P3's hits [N, 6] and its per-horizon PlanningMetric objects (evaluate.py)."""
    metrics = {k: stp3_oracle.PlanningMetric(n_future=2 * k) for k in HORIZONS_S}
    hits = np.zeros((len(tokens), T), bool)
    for i, tok in enumerate(tokens):
        boxes, cats = zip(*[official.boxes(tok, f, "level") for f in official.future(tok)])
        occ = stp3_oracle.get_label(list(boxes), list(cats))
        gt_traj = np.concatenate([np.zeros((1, 2)), official.gt_lidar(tok)])[None]  # index 0: the present
        for k, m in metrics.items():
            n = 2 * k
            hits[i, :n] |= m.update(pred_lidar[i][None, :n], gt_traj[:, 1:n + 1], occ[None, :n]) > 0
    return hits, metrics


def assert_same_hits(ours, official_hits, min_hits=20):
    mismatch = np.argwhere(ours != official_hits)
    assert not len(mismatch), f"{len(mismatch)} sample-steps differ, first {mismatch[:5].tolist()}"
    assert min_hits < official_hits.sum() < 0.5 * official_hits.size  # the scenes exercise hits and misses


def test_uniad_noavg_equals_official_on_lidar_origin_points(world, scored):
    official, view, ids, tokens, gt, valid = world
    pred_lidar, _, scores, rows = scored
    hits, metric = official_uniad(official, tokens, pred_lidar)
    assert_same_hits(_ours_hits(scores, "uniad_noavg", valid), hits)
    res = metric.compute()
    for k, (col, l2) in enumerate(zip(uniad_oracle.horizon_scores(res["obj_box_col"]),
                                      uniad_oracle.horizon_scores(res["L2"])), start=1):
        assert rows["uniad_noavg"][f"Col_{k}s"] == pytest.approx(100 * col, abs=1e-10)
        assert rows["uniad_noavg"][f"L2_{k}s"] == pytest.approx(l2, rel=1e-9)


def test_vad_temavg_equals_official_on_lidar_origin_points(world, scored):
    official, view, ids, tokens, gt, valid = world
    pred_lidar, _, scores, rows = scored
    hits, per_sample = official_vad(official, tokens, pred_lidar)
    assert_same_hits(_ours_hits(scores, "vad_temavg", valid), hits)
    avg = vad_oracle.dataset_average(per_sample)
    for k in HORIZONS_S:
        assert rows["vad_temavg"][f"Col_{k}s"] == pytest.approx(100 * avg[f"plan_obj_box_col_{k}s"], abs=1e-10)
        assert rows["vad_temavg"][f"L2_{k}s"] == pytest.approx(avg[f"plan_L2_{k}s"], rel=1e-9)


def test_stp3_temavg_equals_official_on_lidar_origin_points(world, scored):
    official, view, ids, tokens, gt, valid = world
    pred_lidar, _, scores, rows = scored
    hits, metrics = official_stp3(official, tokens, pred_lidar)
    assert_same_hits(_ours_hits(scores, "stp3_temavg", valid), hits)
    for k, m in metrics.items():
        res = m.compute()
        assert rows["stp3_temavg"][f"Col_{k}s"] == pytest.approx(100 * res["obj_box_col"].mean(), abs=1e-10)
        assert rows["stp3_temavg"][f"L2_{k}s"] == pytest.approx(res["L2"].mean(), rel=1e-9)


@pytest.mark.parametrize("name, official_hits", [("uniad_noavg", official_uniad), ("vad_temavg", official_vad),
                                                  ("stp3_temavg", official_stp3)])
def test_lidar_plans_one_ulp_off_cell_boundaries_equal_official(world, name, official_hits):
    """A LiDAR-frame plan (``kept score --frame lidar``) is scored on its own points: snapped to the 0.5 m cell
    boundaries and moved 1 ulp either way, every sample-step still equals the official code."""
    official, view, ids, tokens, gt, valid = world
    rng = np.random.default_rng(11)
    plan = _planner_outputs(official, tokens, seed=8)
    q = np.round(plan * 2.0) / 2.0
    side = rng.integers(-1, 2, q.shape)
    plan = np.where(side < 0, np.nextafter(q, -np.inf), np.where(side > 0, np.nextafter(q, np.inf), q))
    lidar = view.lidar
    ego = np.stack([lidar_to_ego(p, lidar[0][i], lidar[1][i]) for i, p in enumerate(plan)])
    scores = score_methods({"pred": ego}, gt, valid, view.agents, [get_protocol(name)], exact=False,
                           lidar=lidar, lidar_preds={"pred": plan})
    hits = official_hits(official, tokens, plan)[0]
    assert_same_hits(_ours_hits(scores, name, valid), hits, min_hits=10)


def test_rear_axle_variants_differ_from_the_official_points(world, scored):
    """On these turning, tilted scenes the rear-axle variant is not the official protocol (it keeps its own name)."""
    official, view, ids, tokens, gt, valid = world
    _, pred_ego, scores, rows = scored
    ra = score_methods({"pred": pred_ego}, gt, valid, view.agents, [get_protocol("uniad_noavg_rear_axle")],
                       exact=False)
    assert (_ours_hits(ra, "uniad_noavg_rear_axle", valid) != _ours_hits(scores, "uniad_noavg", valid)).sum() > 0
    assert abs(ra["rows"][0]["L2_3s"] - rows["uniad_noavg"]["L2_3s"]) > 1e-3


# --------------------------------------------------------------------------------- the authors' evaluators


def _authors_eval_L2(official: Official, tokens, pred_ego) -> np.ndarray:
    """eval_L2.py: per step, the mean L2 over the records that have that future sample (6 means)."""
    sums, counts = np.zeros(T), np.zeros(T)
    for tok, p in zip(tokens, pred_ego):
        g = official.gt_rear_axle(tok)
        for i in range(len(g)):
            sums[i] += float(np.hypot(p[i, 0] - g[i, 0], p[i, 1] - g[i, 1]))
            counts[i] += 1
    return sums / counts


def _authors_eval_collision(official: Official, tokens, pred_ego, ignore_z: bool) -> np.ndarray:
    """eval_collision.py: cumulative colliding / annotated boxes over steps 1..t (6 rates), its defaults."""
    length, width, height, inflate = 4.084, 1.85, 1.5, 0.1
    prefixes = ("vehicle", "human", "animal", "movable_object")

    def rect(cx, cy, ln, wd, yaw):
        local = np.array([[ln / 2, wd / 2], [ln / 2, -wd / 2], [-ln / 2, -wd / 2], [-ln / 2, wd / 2]])
        r = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        return local @ r.T + np.array([cx, cy])

    def overlap(c1, c2):
        for ax in (c1[1] - c1[0], c1[3] - c1[0], c2[1] - c2[0], c2[3] - c2[0]):
            ax = ax / (np.linalg.norm(ax) + 1e-12)
            p1, p2 = c1 @ ax, c2 @ ax
            if p1.max() < p2.min() or p2.max() < p1.min():
                return False
        return True

    col, pos = np.zeros(T), np.zeros(T)
    for tok, p in zip(tokens, pred_ego):
        ep0, _ = official.lidar_records(tok)
        t0, q0 = np.array(ep0["translation"]), Quaternion(ep0["rotation"])
        r_g2e = q0.rotation_matrix.T
        yaw0 = math.atan2(q0.rotation_matrix[1, 0], q0.rotation_matrix[0, 0])
        for i, at in enumerate(official.future(tok)):
            prev = p[i - 1] if i else np.zeros(2)
            yaw_p = math.atan2(p[i, 1] - prev[1], p[i, 0] - prev[0])
            ego = rect(p[i, 0], p[i, 1], length + 2 * inflate, width + 2 * inflate, yaw_p)
            n_col = n_box = 0
            for a in official.nusc.get("sample", at)["anns"]:
                ann = official.nusc.get("sample_annotation", a)
                if not ann["category_name"].startswith(prefixes):
                    continue
                n_box += 1
                d = r_g2e @ (np.array(ann["translation"]) - t0)
                w, ln, h = ann["size"]
                rb = Quaternion(ann["rotation"]).rotation_matrix
                yaw_rel = (math.atan2(rb[1, 0], rb[0, 0]) - yaw0 + math.pi) % (2 * math.pi) - math.pi
                box = rect(d[0], d[1], max(0.0, ln + 2 * inflate), max(0.0, w + 2 * inflate), yaw_rel)
                if overlap(ego, box) and (ignore_z or (-height / 2 <= d[2] + h / 2 and d[2] - h / 2 <= height / 2)):
                    n_col += 1
            col[i] += n_col
            pos[i] += n_box
    return np.cumsum(col) / np.cumsum(pos)


@pytest.mark.parametrize("name, ignore_z", [("kept_authors", True), ("kept_authors_z", False)])
def test_kept_authors_equals_their_evaluators(world, scored, name, ignore_z):
    official, view, ids, tokens, gt, valid = world
    _, pred_ego, scores, rows = scored
    l2 = _authors_eval_L2(official, tokens, pred_ego)
    rate = _authors_eval_collision(official, tokens, pred_ego, ignore_z)
    for k in HORIZONS_S:
        assert rows[name][f"L2_{k}s"] == pytest.approx(l2[2 * k - 1], rel=1e-12)
        assert rows[name][f"Col_{k}s"] == pytest.approx(100 * rate[2 * k - 1], rel=1e-12)
    n_col, n_box = scores["object_level"][(name, "pred")]
    assert n_col.sum() > 20 and n_box.sum() > n_col.sum()


def test_height_test_counts_fewer_boxes(scored):
    _, _, scores, _ = scored
    assert scores["object_level"][("kept_authors_z", "pred")][0].sum() < scores["object_level"][("kept_authors", "pred")][0].sum()

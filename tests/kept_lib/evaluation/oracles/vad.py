"""VAD's open-loop planning metric, re-implemented in numpy from the official source (the oracle).

Source: hustvl/VAD @ 1688c4b, ``projects/mmdet3d_plugin/VAD/planner/metric_stp3.py`` (``PlanningMetric``:
``get_birds_eye_view_label``, ``_get_poly_region_in_image``, ``evaluate_single_coll``, ``evaluate_coll``,
``compute_L2``) and ``projects/mmdet3d_plugin/VAD/VAD.py`` (``compute_planner_metric_stp3``; the dataset
averages each number over the samples with ``fut_valid_flag``).

Frame: the t0 LIDAR_TOP frame, x right, y forward; ego trajectories are the cumulative sums of VAD's
per-step offsets (given here already summed). VAD rasterises into an image: ``seg[t, row, col]`` with
row = round((50 - y) / 0.5) (forward is up) and col = round((x + 50) / 0.5).

Agent boxes: VAD moves each t0 box along its GT future offsets and yaw deltas and draws it at the steps
where its future mask is 1; this oracle takes those per-step boxes (x, y, yaw, length, width) directly.
Classes are read from VAD's integer category index: ``human`` 2..8, ``vehicle`` 14..23, which is the
nuScenes-lidarseg numbering below (PeidongLi/SSR#14 discusses the other possible order).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from .skimage_polygon import polygon

EGO_WIDTH, EGO_LENGTH = 1.85, 4.084
CATEGORY_INDEX = {"human": (2, 3, 4, 5, 6, 7, 8), "vehicle": (14, 15, 16, 17, 18, 19, 20, 21, 22, 23)}
LIDARSEG_INDEX = {
    "noise": 0, "animal": 1,
    "human.pedestrian.adult": 2, "human.pedestrian.child": 3, "human.pedestrian.construction_worker": 4,
    "human.pedestrian.personal_mobility": 5, "human.pedestrian.police_officer": 6,
    "human.pedestrian.stroller": 7, "human.pedestrian.wheelchair": 8,
    "movable_object.barrier": 9, "movable_object.debris": 10, "movable_object.pushable_pullable": 11,
    "movable_object.trafficcone": 12, "static_object.bicycle_rack": 13,
    "vehicle.bicycle": 14, "vehicle.bus.bendy": 15, "vehicle.bus.rigid": 16, "vehicle.car": 17,
    "vehicle.construction": 18, "vehicle.emergency.ambulance": 19, "vehicle.emergency.police": 20,
    "vehicle.motorcycle": 21, "vehicle.trailer": 22, "vehicle.truck": 23,
}


class PlanningMetric:
    def __init__(self):
        self.X_BOUND = [-50.0, 50.0, 0.5]
        self.Y_BOUND = [-50.0, 50.0, 0.5]
        self.Z_BOUND = [-10.0, 10.0, 20.0]
        rows = (self.X_BOUND, self.Y_BOUND, self.Z_BOUND)
        dx = np.array([r[2] for r in rows], np.float64)
        bx = np.array([r[0] + r[2] / 2.0 for r in rows], np.float64)
        self.dx, self.bx = dx[:2], bx[:2]
        self.bev_resolution = dx
        self.bev_start_position = bx
        self.bev_dimension = np.array([int((r[1] - r[0]) / r[2]) for r in rows], np.int64)
        self.W, self.H = EGO_WIDTH, EGO_LENGTH

    # ------------------------------------------------------------------------------------------ labels

    def get_label(self, boxes: Sequence[np.ndarray], categories: Sequence[Sequence[str]]) -> np.ndarray:
        """Occupancy = vehicle ∪ human images [T, 200, 200] bool of per-step LiDAR boxes [M_t, 5]."""
        T = len(boxes)
        segmentation = np.zeros((T, self.bev_dimension[0], self.bev_dimension[1]))
        pedestrian = np.zeros((T, self.bev_dimension[0], self.bev_dimension[1]))
        for t in range(T):
            for box, cat in zip(np.asarray(boxes[t], np.float64).reshape(-1, 5), categories[t]):
                category_index = LIDARSEG_INDEX.get(str(cat), -1)
                x_a, y_a, yaw_a, agent_length, agent_width = box
                param = [x_a, y_a, yaw_a, agent_length, agent_width]
                if category_index in CATEGORY_INDEX["vehicle"]:
                    cv2.fillPoly(segmentation[t], [self._get_poly_region_in_image(param)], 1.0)
                if category_index in CATEGORY_INDEX["human"]:
                    cv2.fillPoly(pedestrian[t], [self._get_poly_region_in_image(param)], 1.0)
        return np.logical_or(segmentation, pedestrian)

    def _get_poly_region_in_image(self, param) -> np.ndarray:
        lidar2cv_rot = np.array([[1, 0], [0, -1]])
        x_a, y_a, yaw_a, agent_length, agent_width = param
        trans_a = np.array([[x_a, y_a]]).T
        rot_mat_a = np.array([[np.cos(yaw_a), -np.sin(yaw_a)], [np.sin(yaw_a), np.cos(yaw_a)]])
        agent_corner = np.array([
            [agent_length / 2, -agent_length / 2, -agent_length / 2, agent_length / 2],
            [agent_width / 2, agent_width / 2, -agent_width / 2, -agent_width / 2]])  # [2, 4]
        agent_corner_lidar = rot_mat_a @ agent_corner + trans_a  # [2, 4]
        agent_corner_cv2 = ((lidar2cv_rot @ agent_corner_lidar) - self.bev_start_position[:2, None]
                            + self.bev_resolution[:2, None] / 2.0).T / self.bev_resolution[:2]  # [4, 2]
        return np.round(agent_corner_cv2).astype(np.int32)

    # --------------------------------------------------------------------------------------- collision

    def _footprint_cells(self) -> np.ndarray:
        """The ego box's cells at the origin, (row, col) [32, 2]. The official code rebuilds this on every
        call from the same constants; it is cached here only for speed."""
        if getattr(self, "_rc", None) is None:
            pts = np.array([
                [-self.H / 2.0 + 0.5, self.W / 2.0],
                [self.H / 2.0 + 0.5, self.W / 2.0],
                [self.H / 2.0 + 0.5, -self.W / 2.0],
                [-self.H / 2.0 + 0.5, -self.W / 2.0],
            ])
            pts = (pts - self.bx) / self.dx
            pts[:, [0, 1]] = pts[:, [1, 0]]
            rr, cc = polygon(pts[:, 1], pts[:, 0])
            rc = np.concatenate([rr[:, None], cc[:, None]], axis=-1)
            self._rc = rc
        return self._rc

    def evaluate_single_coll(self, traj: np.ndarray, segmentation: np.ndarray) -> np.ndarray:
        """traj: [n_future, 2] LiDAR (x, y); segmentation: [>= n_future, 200, 200]. Returns [n_future] bool."""
        rc = self._footprint_cells()  # [32, 2]

        n_future = traj.shape[0]
        trajs_ = np.array(traj, np.float64).reshape(n_future, 1, 2)  # the official code deep-copies
        trajs_[:, :, [0, 1]] = trajs_[:, :, [1, 0]]  # (y, x)
        trajs_ = trajs_ / self.dx + rc
        r = np.clip((self.bev_dimension[0] - trajs_[:, :, 0]).astype(np.int32), 0, self.bev_dimension[0] - 1)
        c = np.clip(trajs_[:, :, 1].astype(np.int32), 0, self.bev_dimension[1] - 1)
        collision = np.full(n_future, False)
        for t in range(n_future):
            rr_t, cc_t = r[t], c[t]
            inside = (rr_t >= 0) & (rr_t < self.bev_dimension[0]) & (cc_t >= 0) & (cc_t < self.bev_dimension[1])
            collision[t] = np.any(segmentation[t, rr_t[inside], cc_t[inside]])
        return collision

    def evaluate_coll(self, trajs: np.ndarray, gt_trajs: np.ndarray, segmentation: np.ndarray) -> np.ndarray:
        """trajs, gt_trajs: [B, n_future, 2]; segmentation: [B, 6, 200, 200]. Returns [n_future] counts."""
        B, n_future, _ = trajs.shape
        obj_box_coll_sum = np.zeros(n_future)
        for i in range(B):
            gt_box_coll = self.evaluate_single_coll(gt_trajs[i], segmentation[i])
            free = ~gt_box_coll
            box_coll = self.evaluate_single_coll(trajs[i], segmentation[i])
            obj_box_coll_sum[free] += box_coll[free].astype(np.int64)
        return obj_box_coll_sum

    @staticmethod
    def compute_L2(trajs: np.ndarray, gt_trajs: np.ndarray) -> float:
        """ADE over the given steps. trajs, gt_trajs: [n, 2]."""
        n = trajs.shape[0]
        return float(sum(np.sqrt((trajs[i, 0] - gt_trajs[i, 0]) ** 2 + (trajs[i, 1] - gt_trajs[i, 1]) ** 2)
                         for i in range(n)) / n)


def compute_planner_metric_stp3(metric: PlanningMetric, pred: np.ndarray, gt: np.ndarray,
                                occupancy: np.ndarray, fut_valid_flag: bool) -> tuple[dict[str, float], np.ndarray]:
    """One sample's numbers (``VAD.compute_planner_metric_stp3``). pred, gt: [1, 6, 2]; occupancy: [1, 6, 200, 200].

    Returns:
        (the metric dict, the per-step box-collision counts [6] of its 3 s call, zeros when not valid).
    """
    out: dict[str, float] = {"fut_valid_flag": fut_valid_flag}
    counts = np.zeros(6)
    for i in range(3):
        cur_time = (i + 1) * 2
        if fut_valid_flag:
            out[f"plan_L2_{i + 1}s"] = metric.compute_L2(pred[0, :cur_time], gt[0, :cur_time])
            obj_box_coll = metric.evaluate_coll(pred[:, :cur_time], gt[:, :cur_time], occupancy)
            out[f"plan_obj_box_col_{i + 1}s"] = float(obj_box_coll.mean())
            counts = obj_box_coll
        else:
            out[f"plan_L2_{i + 1}s"] = 0.0
            out[f"plan_obj_box_col_{i + 1}s"] = 0.0
    return out, counts


def dataset_average(per_sample: Sequence[dict[str, float]]) -> dict[str, float]:
    """The dataset's final numbers: each key averaged over the samples whose future is complete."""
    valid = [d for d in per_sample if d["fut_valid_flag"]]
    keys = [k for k in valid[0] if k != "fut_valid_flag"] if valid else []
    return {k: float(np.mean([d[k] for d in valid])) for k in keys}

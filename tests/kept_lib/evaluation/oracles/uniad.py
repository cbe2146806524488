"""UniAD's open-loop planning metric, re-implemented in numpy from the official source (the oracle).

Source: OpenDriveLab/UniAD @ dd161b2,
``projects/mmdet3d_plugin/uniad/dense_heads/planning_head_plugin/planning_metrics.py`` (``PlanningMetric``),
``projects/mmdet3d_plugin/datasets/pipelines/occflow_label.py`` (``GenerateOccFlowLabels``, the occupancy
label), ``projects/mmdet3d_plugin/datasets/nuscenes_e2e_dataset.py`` (class ids; a future frame past the
scene end has no boxes) and ``projects/configs/stage2_e2e/base_e2e.py`` (``only_vehicle=True``,
``filter_invisible=False``).

Frame: the t0 LIDAR_TOP frame, x right, y forward. Trajectories are LiDAR-origin waypoints; boxes are
(x, y, yaw, length, width) with the length along the heading ``yaw`` (radians from +x, counter-clockwise).
The segmentation is ``seg[t, row, col]`` with row ↔ y and column ↔ x (``cv2.fillPoly`` of (x, y) index
points).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from .skimage_polygon import polygon

X_BOUND = (-50.0, 50.0, 0.5)
Y_BOUND = (-50.0, 50.0, 0.5)
Z_BOUND = (-10.0, 10.0, 20.0)
IGNORE_INDEX = 255

# mmdet3d's NuScenesDataset.NameMapping: nuScenes category -> detection class. Categories that are not
# keys (vehicle.emergency.*, animal, the other human.* and movable_object.*) keep their raw name, are not in
# CLASSES and get label -1.
NAME_MAPPING = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}
CLASSES = ("car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle",
           "pedestrian", "traffic_cone")
VEHICLE_CLASSES = ("car", "bus", "construction_vehicle", "bicycle", "motorcycle", "truck", "trailer")


def gen_dx_bx(xbound, ybound, zbound):
    """Cell size, centre of the first cell and cell count per axis (occ_head_plugin/utils.py)."""
    rows = (xbound, ybound, zbound)
    dx = np.array([r[2] for r in rows], np.float64)
    bx = np.array([r[0] + r[2] / 2.0 for r in rows], np.float64)
    nx = np.array([int((r[1] - r[0]) / r[2]) for r in rows], np.int64)
    return dx, bx, nx


def label_of(category: str) -> int:
    """The mmdet3d class id of a nuScenes category (-1 when it is not one of the 10 classes)."""
    name = NAME_MAPPING.get(category, category)
    return CLASSES.index(name) if name in CLASSES else -1


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Bottom-face corners [M, 4, 2] (x, y) of LiDAR-frame boxes [M, 5], in cyclic order."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 5)
    x, y, yaw, length, width = boxes.T
    along = np.stack([np.cos(yaw), np.sin(yaw)], -1) * (length / 2)[:, None]  # [M, 2]
    across = np.stack([-np.sin(yaw), np.cos(yaw)], -1) * (width / 2)[:, None]
    centre = np.stack([x, y], -1)
    return np.stack([centre - along - across, centre - along + across, centre + along + across,
                     centre + along - across], 1)


def occupancy_label(boxes: Sequence[np.ndarray | None], categories: Sequence[Sequence[str]],
                    only_vehicle: bool = True) -> np.ndarray:
    """``GenerateOccFlowLabels.__call__``'s segmentation for the future frames 1..T.

    Args:
        boxes: per future frame, [M, 5] LiDAR-frame boxes already moved into the t0 LiDAR frame
            (``reframe_boxes``), or None for a frame past the scene end.
        categories: per frame, the M nuScenes category names.
        only_vehicle: keep the 7 vehicle classes only (the UniAD config); else vehicles + pedestrian.

    Returns:
        [T, 200, 200] float64: 1 where a box is, 0 elsewhere, 255 everywhere in a missing frame.
    """
    res, start, dim = gen_dx_bx(X_BOUND, Y_BOUND, Z_BOUND)  # calculate_birds_eye_view_parameters
    wanted = VEHICLE_CLASSES if only_vehicle else VEHICLE_CLASSES + ("pedestrian",)
    filter_ids = np.array([CLASSES.index(c) for c in wanted])
    out = []
    for b, cats in zip(boxes, categories):
        if b is None:
            out.append(np.ones((dim[1], dim[0])) * IGNORE_INDEX)
            continue
        seg = np.zeros((dim[1], dim[0]))
        labels = np.array([label_of(c) for c in cats], np.int64)
        b = np.asarray(b, np.float64).reshape(-1, 5)[np.isin(labels, filter_ids)]
        if len(b):
            corners = box_corners(b)
            corners = np.round((corners - start[:2] + res[:2] / 2.0) / res[:2]).astype(np.int32)
            for poly in corners:
                cv2.fillPoly(seg, [poly], 1.0)
        out.append(seg)
    return np.stack(out)


class PlanningMetric:
    """``PlanningMetric`` of UniAD: per-step L2 and box collision sums over samples, divided by the count."""

    def __init__(self, n_future: int = 6):
        dx, bx, _ = gen_dx_bx(X_BOUND, Y_BOUND, Z_BOUND)
        self.dx, self.bx = dx[:2], bx[:2]
        self.bev_dimension = gen_dx_bx(X_BOUND, Y_BOUND, Z_BOUND)[2]
        self.W, self.H = 1.85, 4.084
        self.n_future = n_future
        self.obj_box_col = np.zeros(n_future)
        self.L2 = np.zeros(n_future)
        self.total = 0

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
            rr, cc = polygon(pts[:, 1], pts[:, 0])  # rr: along y (forward), cc: along x
            rc = np.concatenate([rr[:, None], cc[:, None]], axis=-1)  # [32, 2]
            self._rc = rc
        return self._rc

    def evaluate_single_coll(self, traj: np.ndarray, segmentation: np.ndarray) -> np.ndarray:
        """Footprint collision per step. traj: [n_future, 2] (x, y); segmentation: [n_future, 200, 200]."""
        rc = self._footprint_cells()  # [32, 2]

        n_future = traj.shape[0]
        trajs = np.array(traj, np.float64).reshape(n_future, 1, 2)
        trajs[:, :, [0, 1]] = trajs[:, :, [1, 0]]  # (y, x)
        trajs = trajs / self.dx + rc  # [n_future, 32, 2]
        r = np.clip(trajs[:, :, 0].astype(np.int32), 0, self.bev_dimension[0] - 1)
        c = np.clip(trajs[:, :, 1].astype(np.int32), 0, self.bev_dimension[1] - 1)
        collision = np.full(n_future, False)
        for t in range(n_future):
            rr_t, cc_t = r[t], c[t]
            inside = (rr_t >= 0) & (rr_t < self.bev_dimension[0]) & (cc_t >= 0) & (cc_t < self.bev_dimension[1])
            collision[t] = np.any(segmentation[t, rr_t[inside], cc_t[inside]])
        return collision

    def evaluate_coll(self, trajs: np.ndarray, gt_trajs: np.ndarray, segmentation: np.ndarray) -> np.ndarray:
        """Box collisions of the prediction at steps where the GT box is free, summed over the batch. [n_future]."""
        B, n_future, _ = trajs.shape
        trajs = trajs * np.array([-1, 1])
        gt_trajs = gt_trajs * np.array([-1, 1])
        obj_box_coll_sum = np.zeros(n_future)
        for i in range(B):
            gt_box_coll = self.evaluate_single_coll(gt_trajs[i], segmentation[i])
            free = ~gt_box_coll
            box_coll = self.evaluate_single_coll(trajs[i], segmentation[i])
            obj_box_coll_sum[free] += box_coll[free].astype(np.int64)
        return obj_box_coll_sum

    @staticmethod
    def compute_L2(trajs: np.ndarray, gt_trajs: np.ndarray, gt_trajs_mask: np.ndarray) -> np.ndarray:
        """[B, n_future]: the mask multiplies the squared difference inside the root."""
        return np.sqrt((((trajs[:, :, :2] - gt_trajs[:, :, :2]) ** 2) * gt_trajs_mask).sum(axis=-1))

    def update(self, trajs, gt_trajs, gt_trajs_mask, segmentation) -> np.ndarray:
        """Add one batch. trajs, gt_trajs: [B, n_future, 2]; gt_trajs_mask: [B, n_future, 2] (0/1);
        segmentation: [B, n_future, 200, 200]. Returns this batch's box-collision counts [n_future]."""
        trajs, gt_trajs = np.array(trajs, np.float64), np.array(gt_trajs, np.float64)
        assert trajs.shape == gt_trajs.shape
        trajs[..., 0] = -trajs[..., 0]  # the official update negates x on the caller's tensors
        gt_trajs[..., 0] = -gt_trajs[..., 0]
        L2 = self.compute_L2(trajs, gt_trajs, np.asarray(gt_trajs_mask, np.float64))
        obj_box_coll_sum = self.evaluate_coll(trajs[:, :, :2], gt_trajs[:, :, :2], segmentation)
        self.obj_box_col += obj_box_coll_sum
        self.L2 += L2.sum(axis=0)
        self.total += len(trajs)
        return obj_box_coll_sum

    def compute(self) -> dict[str, np.ndarray]:
        return {"obj_box_col": self.obj_box_col / self.total, "L2": self.L2 / self.total}


def horizon_scores(per_step: np.ndarray, strategy: str = "uniad") -> list[float]:
    """The 1 s / 2 s / 3 s numbers from a per-step vector (nuscenes_e2e_dataset ``planning_evaluation_strategy``):
    ``"uniad"`` takes step 2k, ``"stp3"`` the mean of steps 1..2k."""
    if strategy == "uniad":
        return [float(per_step[2 * k - 1]) for k in (1, 2, 3)]
    return [float(per_step[: 2 * k].mean()) for k in (1, 2, 3)]

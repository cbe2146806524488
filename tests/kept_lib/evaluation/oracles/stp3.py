"""ST-P3's open-loop planning metric, re-implemented in numpy from the official source (the oracle).

Source: OpenDriveLab/ST-P3 @ 6b11e13, ``stp3/metrics.py`` (``PlanningMetric``), ``evaluate.py`` (one metric
object per horizon k with ``n_future = 2k``, fed ``final_traj[:, :2k]``, ``gt_trajectory[:, 1:2k+1]`` and the
vehicle ∪ pedestrian occupancy ``[:, :2k]``; each reported number is ``value.mean()`` over those steps),
``stp3/datas/NuscenesData.py`` (``get_birds_eye_view_label``, ``_get_poly_region_in_image``,
``get_gt_trajectory``) and ``stp3/config.py`` (bounds ±50 m at 0.5 m, ego 1.85 m × 4.084 m).

Frames: the trajectory is the LIDAR_TOP pose in the t0 LiDAR frame (x right, y forward; ``get_global_pose``),
while the occupancy is rasterised in the ego frame of the LiDAR timestamp (rear axle, yaw only: x forward,
y left) with ``seg[row, col]``, row ↔ x and column ↔ y. ``evaluate_coll`` negates the trajectory's x, so
its (-x_right, y_forward) = (left, forward) lands on that grid with the displacement drawn from the rear
axle. Boxes are (x, y, yaw, length, width) in the t0 ego frame.

Not reproduced (label generation, not the metric): ST-P3 rasterises each future frame in its own ego
frame and warps it into t0 with nearest-neighbour resampling, and draws only instances already seen in
the past/present frames; this oracle rasterises boxes given in the t0 ego frame.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from .skimage_polygon import polygon

X_BOUND = (-50.0, 50.0, 0.5)  # forward
Y_BOUND = (-50.0, 50.0, 0.5)  # sides
Z_BOUND = (-10.0, 10.0, 20.0)
EGO_WIDTH, EGO_HEIGHT = 1.85, 4.084


def _bev_parameters():
    rows = (X_BOUND, Y_BOUND, Z_BOUND)
    res = np.array([r[2] for r in rows], np.float64)
    start = np.array([r[0] + r[2] / 2.0 for r in rows], np.float64)
    dim = np.array([int((r[1] - r[0]) / r[2]) for r in rows], np.int64)
    return res, start, dim


def bottom_corners(boxes: np.ndarray) -> np.ndarray:
    """nuScenes ``Box.bottom_corners()[:2].T`` of ego-frame boxes [M, 5]: [M, 4, 2] (x, y), cyclic."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 5)
    x, y, yaw, length, width = boxes.T
    out = []
    for sl, sw in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
        dl, dw = sl * length / 2, sw * width / 2
        out.append(np.stack([x + np.cos(yaw) * dl - np.sin(yaw) * dw, y + np.sin(yaw) * dl + np.cos(yaw) * dw], -1))
    return np.stack(out, 1)


def get_label(boxes: Sequence[np.ndarray], categories: Sequence[Sequence[str]]) -> np.ndarray:
    """Occupancy = vehicle ∪ pedestrian [T, 200, 200] bool (``get_birds_eye_view_label`` per frame, then
    ``torch.logical_or(segmentation, pedestrian)`` in evaluate.py)."""
    res, start, dim = _bev_parameters()
    out = []
    for b, cats in zip(boxes, categories):
        segmentation = np.zeros((dim[0], dim[1]))
        pedestrian = np.zeros((dim[0], dim[1]))
        b = np.asarray(b, np.float64).reshape(-1, 5)
        corners = bottom_corners(b)
        for k, cat in enumerate(cats):
            pts = np.round((corners[k] - start[:2] + res[:2] / 2.0) / res[:2]).astype(np.int32)
            pts[:, [1, 0]] = pts[:, [0, 1]]  # (y index, x index): OpenCV (column, row)
            if "vehicle" in cat:
                cv2.fillPoly(segmentation, [pts], 1.0)
            elif "human" in cat:
                cv2.fillPoly(pedestrian, [pts], 1.0)
        out.append(np.logical_or(segmentation, pedestrian))
    return np.stack(out)


class PlanningMetric:
    def __init__(self, n_future: int = 4):
        res, start, dim = _bev_parameters()
        self.dx, self.bx = res[:2], start[:2]
        self.bev_dimension = dim
        self.W, self.H = EGO_WIDTH, EGO_HEIGHT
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
            rr, cc = polygon(pts[:, 1], pts[:, 0])
            rc = np.concatenate([rr[:, None], cc[:, None]], axis=-1)
            self._rc = rc
        return self._rc

    def evaluate_single_coll(self, traj: np.ndarray, segmentation: np.ndarray) -> np.ndarray:
        rc = self._footprint_cells()  # [32, 2]

        n_future = traj.shape[0]
        trajs = np.array(traj, np.float64).reshape(n_future, 1, 2)
        trajs[:, :, [0, 1]] = trajs[:, :, [1, 0]]
        trajs = trajs / self.dx + rc
        r = np.clip(trajs[:, :, 0].astype(np.int32), 0, self.bev_dimension[0] - 1)
        c = np.clip(trajs[:, :, 1].astype(np.int32), 0, self.bev_dimension[1] - 1)
        collision = np.full(n_future, False)
        for t in range(n_future):
            rr_t, cc_t = r[t], c[t]
            inside = (rr_t >= 0) & (rr_t < self.bev_dimension[0]) & (cc_t >= 0) & (cc_t < self.bev_dimension[1])
            collision[t] = np.any(segmentation[t, rr_t[inside], cc_t[inside]])
        return collision

    def evaluate_coll(self, trajs: np.ndarray, gt_trajs: np.ndarray, segmentation: np.ndarray) -> np.ndarray:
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
    def compute_L2(trajs: np.ndarray, gt_trajs: np.ndarray) -> np.ndarray:
        return np.sqrt(((trajs[:, :, :2] - gt_trajs[:, :, :2]) ** 2).sum(axis=-1))

    def update(self, trajs, gt_trajs, segmentation) -> np.ndarray:
        """trajs, gt_trajs: [B, n_future, 2]; segmentation: [B, n_future, 200, 200]. Returns the batch's counts."""
        trajs, gt_trajs = np.asarray(trajs, np.float64), np.asarray(gt_trajs, np.float64)
        assert trajs.shape == gt_trajs.shape
        L2 = self.compute_L2(trajs, gt_trajs)
        obj_box_coll_sum = self.evaluate_coll(trajs[:, :, :2], gt_trajs[:, :, :2], segmentation)
        self.obj_box_col += obj_box_coll_sum
        self.L2 += L2.sum(axis=0)
        self.total += len(trajs)
        return obj_box_coll_sum

    def compute(self) -> dict[str, np.ndarray]:
        return {"obj_box_col": self.obj_box_col / self.total, "L2": self.L2 / self.total}

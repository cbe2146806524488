"""The sensor rig: six nuScenes-like cameras and LIDAR_TOP, and the lidar ray caster.

Intrinsics and extrinsics follow the nuScenes vehicle (rounded values of its calibrated_sensor table,
1600x900 cameras), with the intrinsics scaled to the configured image size. Camera frames are the
devkit's: x right, y down, z forward; the ego frame is x forward, y left, z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pyquaternion import Quaternion

from kept_lib.dataset.constants import SURROUND_CAMERAS

NUSCENES_WIDTH, NUSCENES_HEIGHT = 1600, 900

# channel -> (focal length px @1600x900, principal point (cx, cy) px, translation in ego frame m, yaw deg),
# one entry per channel of SURROUND_CAMERAS
_CAMERAS: dict[str, tuple[float, tuple[float, float], tuple[float, float, float], float]] = {
    "CAM_FRONT": (1266.4, (816.3, 491.5), (1.70, 0.016, 1.51), 0.0),
    "CAM_FRONT_RIGHT": (1260.5, (807.9, 495.3), (1.55, -0.493, 1.50), -55.0),
    "CAM_FRONT_LEFT": (1272.6, (826.6, 479.8), (1.52, 0.495, 1.51), 55.0),
    "CAM_BACK": (809.2, (829.2, 481.8), (0.03, 0.003, 1.58), 180.0),
    "CAM_BACK_LEFT": (1256.7, (792.1, 492.8), (1.04, 0.811, 1.56), 110.0),
    "CAM_BACK_RIGHT": (1259.5, (807.3, 501.2), (1.05, -0.487, 1.57), -110.0),
}
LIDAR_TRANSLATION = (0.943, 0.0, 1.841)  # m, ego frame
LIDAR_YAW_DEG = -90.0  # the nuScenes LIDAR_TOP x axis points to the ego's right
LIDAR_ELEVATION_DEG = (-20.0, 3.0)  # lowest and highest ring
LIDAR_RANGE_M = 70.0

# A forward-looking camera's axes in the ego frame: camera z -> ego x, camera x -> ego -y, camera y -> ego -z.
_CAM_TO_EGO_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Camera:
    """A calibrated camera: intrinsic K, rotation and translation camera -> ego, image size."""

    channel: str
    intrinsic: np.ndarray  # (3, 3)
    rotation: np.ndarray  # (3, 3) camera -> ego
    translation: np.ndarray  # (3,) camera origin in the ego frame, m
    width: int
    height: int

    @property
    def quaternion(self) -> list[float]:
        return [round(float(c), 8) for c in Quaternion(matrix=self.rotation).elements]

    def pixel_rays(self) -> np.ndarray:
        """(H*W, 3) rays K^-1 [u + 0.5, v + 0.5, 1] through every pixel centre, in the camera frame."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
        return pix @ np.linalg.inv(self.intrinsic).T


def camera_rig(width: int, height: int) -> list[Camera]:
    """The six cameras (``SURROUND_CAMERAS`` order) with intrinsics scaled from 1600x900 to ``width`` x ``height``."""
    sx, sy = width / NUSCENES_WIDTH, height / NUSCENES_HEIGHT
    cams = []
    for channel in SURROUND_CAMERAS:
        focal, (cx, cy), t, yaw = _CAMERAS[channel]
        # one focal scale keeps square pixels when the aspect ratio differs from 16:9
        f = focal * sx
        k = np.array([[round(f, 4), 0.0, round(cx * sx, 4)], [0.0, round(f, 4), round(cy * sy, 4)], [0.0, 0.0, 1.0]])
        rot = yaw_matrix(np.deg2rad(yaw)) @ _CAM_TO_EGO_FORWARD
        # round-trip through the rounded quaternion so the renderer uses exactly what the table stores
        q = Quaternion([round(float(c), 8) for c in Quaternion(matrix=rot, atol=1e-7).elements])
        cams.append(Camera(channel, k, q.rotation_matrix, np.array(t, dtype=np.float64), width, height))
    return cams


def lidar_quaternion() -> list[float]:
    q = Quaternion(axis=[0.0, 0.0, 1.0], degrees=LIDAR_YAW_DEG)
    return [round(float(c), 8) for c in q.elements]


def cast_lidar(boxes_ego: np.ndarray, rings: int, azimuth_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Cast LIDAR_TOP rays against the ground and vertical box prisms.

    Args:
        boxes_ego: (N, 6) boxes in the ego frame: centre x, y, yaw, width, length, height (z from 0 to h).
        rings: number of elevation rings between LIDAR_ELEVATION_DEG.
        azimuth_steps: rays per ring.

    Returns:
        points: (P, 5) float32 x, y, z, intensity, ring index in the LIDAR_TOP frame (the .pcd.bin layout).
        hits_per_box: (N,) int number of returned points on each box (num_lidar_pts).
    """
    elev = np.deg2rad(np.linspace(*LIDAR_ELEVATION_DEG, rings))
    az = np.linspace(-np.pi, np.pi, azimuth_steps, endpoint=False)
    el_grid, az_grid = np.meshgrid(elev, az, indexing="ij")  # (R, A)
    dir_xy = np.stack([np.cos(az_grid), np.sin(az_grid)], axis=-1)  # (R, A, 2) horizontal unit direction
    slope = np.tan(el_grid)  # dz per metre of horizontal travel
    origin = np.array(LIDAR_TRANSLATION)
    t_ground = np.where(slope < -1e-6, origin[2] / np.maximum(-slope, 1e-6), np.inf)
    t_best = np.minimum(t_ground, LIDAR_RANGE_M)
    hit_box = np.full(el_grid.shape, -1)
    n_box = len(boxes_ego)
    if n_box:
        cx, cy, yaw, w, l, hgt = (boxes_ego[:, i] for i in range(6))
        c, s = np.cos(yaw), np.sin(yaw)
        # ray origin and direction in each box frame (horizontal slab test)
        ox, oy = origin[0] - cx, origin[1] - cy
        lo_x = c * ox + s * oy
        lo_y = -s * ox + c * oy
        dxr = dir_xy[..., 0:1] * c + dir_xy[..., 1:2] * s  # (R, A, N)
        dyr = -dir_xy[..., 0:1] * s + dir_xy[..., 1:2] * c
        with np.errstate(divide="ignore", invalid="ignore"):
            tx1, tx2 = (-l / 2 - lo_x) / dxr, (l / 2 - lo_x) / dxr
            ty1, ty2 = (-w / 2 - lo_y) / dyr, (w / 2 - lo_y) / dyr
        t_near = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))
        t_far = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
        z_at = origin[2] + slope[..., None] * t_near
        hits = (t_near <= t_far) & (t_near > 0.3) & (z_at >= 0.0) & (z_at <= hgt)
        t_hit = np.where(hits, t_near, np.inf)
        nearest = np.argmin(t_hit, axis=-1)
        t_nearest = np.take_along_axis(t_hit, nearest[..., None], axis=-1)[..., 0]
        closer = t_nearest < t_best
        t_best = np.where(closer, t_nearest, t_best)
        hit_box = np.where(closer, nearest, -1)
    valid = t_best < LIDAR_RANGE_M
    pts_ego = np.stack([origin[0] + dir_xy[..., 0] * t_best, origin[1] + dir_xy[..., 1] * t_best,
                        origin[2] + slope * t_best], axis=-1)[valid]
    intensity = np.where(hit_box[valid] >= 0, 40.0, 8.0)
    ring = np.broadcast_to(np.arange(rings)[:, None], el_grid.shape)[valid].astype(np.float64)
    # ego -> lidar frame: subtract the translation, rotate by the inverse lidar yaw
    rot = yaw_matrix(np.deg2rad(LIDAR_YAW_DEG))
    pts_lidar = (pts_ego - origin) @ rot  # row-vector form of rot.T @ p
    points = np.concatenate([pts_lidar, intensity[:, None], ring[:, None]], axis=1).astype(np.float32)
    counts = np.bincount(hit_box[valid][hit_box[valid] >= 0], minlength=n_box) if n_box else np.zeros(0, int)
    return points, counts


def box_visibility(boxes_ego: np.ndarray, n_rays: int = 720) -> np.ndarray:
    """Fraction of each box's outline seen from the ego's roof, ignoring heights (a 2D ray cast).

    Args:
        boxes_ego: (N, 6) as in :func:`cast_lidar`.
        n_rays: horizontal rays around the ego.

    Returns:
        (N,) visible fraction in [0, 1]: rays that hit the box first over rays that hit it at all; a box
        smaller than one ray counts as its centre ray.
    """
    n_box = len(boxes_ego)
    if n_box == 0:
        return np.zeros(0)
    origin = np.array(LIDAR_TRANSLATION[:2])
    az = np.linspace(-np.pi, np.pi, n_rays, endpoint=False)
    centre_az = np.arctan2(boxes_ego[:, 1] - origin[1], boxes_ego[:, 0] - origin[0])
    az = np.concatenate([az, centre_az])
    dirs = np.stack([np.cos(az), np.sin(az)], axis=1)  # (A, 2)
    cx, cy, yaw, w, l = (boxes_ego[:, i] for i in range(5))
    c, s = np.cos(yaw), np.sin(yaw)
    ox, oy = origin[0] - cx, origin[1] - cy
    lo_x, lo_y = c * ox + s * oy, -s * ox + c * oy
    dxr = dirs[:, 0:1] * c + dirs[:, 1:2] * s
    dyr = -dirs[:, 0:1] * s + dirs[:, 1:2] * c
    with np.errstate(divide="ignore", invalid="ignore"):
        tx1, tx2 = (-l / 2 - lo_x) / dxr, (l / 2 - lo_x) / dxr
        ty1, ty2 = (-w / 2 - lo_y) / dyr, (w / 2 - lo_y) / dyr
    t_near = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))
    t_far = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
    hits = (t_near <= t_far) & (t_far > 0.0)
    t_hit = np.where(hits, np.maximum(t_near, 0.0), np.inf)  # (A, N)
    first = np.argmin(t_hit, axis=1)
    first_hit = np.isfinite(t_hit[np.arange(len(az)), first])
    seen = np.zeros_like(hits)
    seen[np.arange(len(az))[first_hit], first[first_hit]] = True
    grid_hits, grid_seen = hits[:n_rays].sum(axis=0), seen[:n_rays].sum(axis=0)
    centre_idx = n_rays + np.arange(n_box)
    centre_seen = seen[centre_idx, np.arange(n_box)].astype(float)
    return np.where(grid_hits >= 2, grid_seen / np.maximum(grid_hits, 1), centre_seen)

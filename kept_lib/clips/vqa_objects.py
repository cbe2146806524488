"""Rows of ``vqa_objects.parquet``: the annotated objects visible in CAM_FRONT at each clip's t0, with size,
distance and 2D box (the facts the VQA questions are written from)."""

from __future__ import annotations

import numpy as np

from kept_lib.clips.annotation_index import Annotations, gather_annotations
from kept_lib.clips.config import ClipsConfig
from kept_lib.clips.geometry import to_frame
from kept_lib.clips.keyframes import Keyframes

# Box corner template of nuscenes.utils.data_classes.Box.corners, scaled by (l, w, h) / 2.
_CORNERS = 0.5 * np.array(
    [[1, 1, 1, 1, -1, -1, -1, -1], [1, -1, -1, 1, 1, -1, -1, 1], [1, 1, -1, -1, 1, 1, -1, -1]], dtype=np.float64
)


def vqa_object_columns(kf: Keyframes, ann: Annotations, clip_id: np.ndarray, g: np.ndarray,
                       cfg: ClipsConfig) -> dict[str, np.ndarray]:
    """Objects visible in CAM_FRONT at each clip's t0, with size, distance and 2D box.

    Visibility follows the devkit's ``box_in_image(..., BoxVisibility.ANY)``: every corner at least
    0.1 m in front of the camera and at least one corner inside the image and more than 1 m deep.
    Corners are projected with ``nuscenes.utils.geometry_utils.view_points`` and the camera
    intrinsic, one call per distinct CAM_FRONT calibration. The 2D box is the corners' bounding box
    clipped to the image. Distance is horizontal, from the ego (at the CAM_FRONT time) to the box centre.

    Returns:
        Column dict of the vqa_objects schema.
    """
    from nuscenes.utils.geometry_utils import view_points

    q, a = gather_annotations(ann, g)
    kfi = g[q]
    cf = kf.cam_front
    center_e = to_frame(ann.translation[a][:, None, :], cf["ego_translation"][kfi], cf["ego_rotation"][kfi])[:, 0]
    distance = np.linalg.norm(center_e[:, :2], axis=1)
    pre = (distance <= cfg.vqa_max_distance_m) & (ann.visibility[a] >= cfg.vqa_min_visibility)
    q, a, kfi, distance = q[pre], a[pre], kfi[pre], distance[pre]
    wlh = ann.size[a]
    local = _CORNERS[None] * wlh[:, [1, 0, 2], None]  # (A, 3, 8): x by length, y by width, z by height
    corners_g = np.einsum("aij,ajk->aki", ann.rotation[a], local) + ann.translation[a][:, None, :]  # (A, 8, 3)
    corners_e = to_frame(corners_g, cf["ego_translation"][kfi], cf["ego_rotation"][kfi])
    corners_s = to_frame(corners_e, cf["sensor_translation"][kfi], cf["sensor_rotation"][kfi])  # (A, 8, 3)
    depth = corners_s[:, :, 2]
    in_front = (depth > 0.1).all(axis=1)
    q, a, kfi, distance, corners_s, depth = (x[in_front] for x in (q, a, kfi, distance, corners_s, depth))
    uv = np.zeros(corners_s.shape[:2] + (2,))
    calib = cf["calib_index"][kfi]
    for c in np.unique(calib):  # one view_points call per camera calibration
        sel = calib == c
        pts = corners_s[sel].reshape(-1, 3).T  # (3, n*8)
        proj = view_points(pts, cf["intrinsic"][kfi[sel][0]], normalize=True)[:2]
        uv[sel] = proj.T.reshape(-1, 8, 2)
    width, height = cf["width"][kfi][:, None], cf["height"][kfi][:, None]
    vis = (uv[..., 0] > 0) & (uv[..., 0] < width) & (uv[..., 1] > 0) & (uv[..., 1] < height) & (depth > 1)
    x0 = np.clip(uv[..., 0].min(axis=1), 0, width[:, 0])
    x1 = np.clip(uv[..., 0].max(axis=1), 0, width[:, 0])
    y0 = np.clip(uv[..., 1].min(axis=1), 0, height[:, 0])
    y1 = np.clip(uv[..., 1].max(axis=1), 0, height[:, 0])
    keep = vis.any(axis=1) & (np.minimum(x1 - x0, y1 - y0) >= cfg.vqa_min_box_px)
    q, a, kfi = q[keep], a[keep], kfi[keep]
    return {
        "clip_id": clip_id[q],
        "sample_token": kf.sample_token[kfi],
        "instance_token": ann.instance_token[a],
        "category": ann.category[a],
        "width": ann.size[a, 0],
        "length": ann.size[a, 1],
        "height": ann.size[a, 2],
        "distance": distance[keep],
        "box2d_x0": x0[keep],
        "box2d_y0": y0[keep],
        "box2d_x1": x1[keep],
        "box2d_y1": y1[keep],
        "visibility": ann.visibility[a].astype(np.int8),
    }

"""The renderer draws annotated boxes where the devkit projects them."""

from __future__ import annotations

import numpy as np
from nuscenes.utils.geometry_utils import BoxVisibility, box_in_image, view_points
from PIL import Image

from kept_lib.synthetic import writer
from kept_lib.synthetic.render import BoxSet, CameraRenderer
from kept_lib.synthetic.scene import build_scene, ground_texture, keyframe_boxes
from kept_lib.synthetic.sensors import camera_rig
from kept_lib.synthetic.tables import make_token


def _frame(tiny_cfg, scene_index: int, k: int):
    """Re-render keyframe k of a scene exactly as the generator did, with and without its agents."""
    scene = build_scene(tiny_cfg, scene_index)
    cam = next(c for c in camera_rig(tiny_cfg.image_width, tiny_cfg.image_height) if c.channel == "CAM_FRONT")
    renderer = CameraRenderer(cam)
    traj = scene.traj
    ego_q = writer._quat_yaw(traj.yaw[k, 0])
    ego_xy = np.round([traj.x[k, 0], traj.y[k, 0]], 4)
    boxes = keyframe_boxes(scene, k)
    n_agents = len(traj.agents) - 1
    boxes.centre[:n_agents, :2] = np.round(boxes.centre[:n_agents, :2], 4)
    boxes.yaw[:n_agents] = [writer._yaw_of(writer._quat_yaw(y)) for y in boxes.yaw[:n_agents]]
    ground = ground_texture(scene, tiny_cfg)
    grass = np.array(scene.palette["grass"], dtype=np.float32)
    args = (ego_xy, writer._yaw_of(ego_q), ground, grass)
    with_agents, drawn = renderer.render(*args, boxes, scene.look, frame_index=k)
    keep = boxes.ids < 0
    scenery_only = BoxSet(*(getattr(boxes, f)[keep] for f in BoxSet.__dataclass_fields__))
    without, _ = renderer.render(*args, scenery_only, scene.look, frame_index=k)
    return np.asarray(with_agents), np.asarray(without), drawn


def test_devkit_projection_matches_renderer(tiny_nusc, tiny_cfg):
    nusc = tiny_nusc
    checked = 0
    for scene_index, scene in enumerate(nusc.scene):
        token, k = scene["first_sample_token"], 0
        while token and checked < 6:
            sample = nusc.get("sample", token)
            cam_token = sample["data"]["CAM_FRONT"]
            _, boxes, intrinsic = nusc.get_sample_data(cam_token, box_vis_level=BoxVisibility.ALL)
            if boxes:
                rendered, background, drawn = _frame(tiny_cfg, scene_index, k)
                stored = np.asarray(Image.open(nusc.get_sample_data_path(cam_token)).convert("RGB"))
                # the JPEG on disk is this very frame (up to compression)
                assert np.abs(stored.astype(int) - rendered.astype(int)).mean() < 6.0
                sd = nusc.get("sample_data", cam_token)
                for box in boxes:
                    assert box_in_image(box, intrinsic, (sd["width"], sd["height"]), vis_level=BoxVisibility.ALL)
                    ann = nusc.get("sample_annotation", box.token)
                    agent = next(a for a in range(1, 1000)
                                 if make_token(tiny_cfg.seed, "instance", scene_index, a) == ann["instance_token"])
                    uv = view_points(box.corners(), intrinsic, normalize=True)[:2].T  # (8, 2)
                    assert agent in drawn
                    # same eight corners (in another order) to a thousandth of a pixel
                    dist = np.linalg.norm(uv[:, None, :] - drawn[agent][None, :, :], axis=2)
                    assert dist.min(axis=1).max() < 1e-3
                    # and the pixels there changed when the agents were drawn (unless an occluder is nearer)
                    u0, v0 = np.clip(uv.min(axis=0).astype(int), 0, None)
                    u1, v1 = uv.max(axis=0).astype(int) + 1
                    changed = np.abs(rendered[v0:v1, u0:u1].astype(int) - background[v0:v1, u0:u1]).sum(axis=2) > 0
                    assert changed.any()
                    checked += 1
            token, k = sample["next"], k + 1
    assert checked > 0, "no box fully inside CAM_FRONT in the tiny world"

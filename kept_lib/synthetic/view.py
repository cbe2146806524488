"""Render a scene for a person to look at: CAM_FRONT frames beside a bird's-eye view.

Reads any nuScenes dataroot through the devkit (synthetic or real): the BEV shows the drivable area from
the map mask, the annotated boxes, the ego and its whole trajectory in the current ego frame (x forward =
up), past in grey and future in blue.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw
from pyquaternion import Quaternion

from kept_lib.dataset.constants import FRONT_CAMERA
from kept_lib.dataset.paths import path_inside

PANEL_HEIGHT = 216  # px of each panel in the sheet
BEV_RANGE_M = 40.0  # the BEV shows +-BEV_RANGE_M around the ego
_CATEGORY_COLOURS = {
    "vehicle": (230, 120, 30), "human": (40, 160, 230), "movable_object": (250, 220, 40), "animal": (200, 60, 200),
    "static_object": (150, 150, 150),
}


def _ego_matrix(pose: dict) -> tuple[np.ndarray, np.ndarray]:
    rot = Quaternion(pose["rotation"]).rotation_matrix
    return rot, np.array(pose["translation"])


def _bev_panel(nusc, sample: dict, ego_poses: list[dict], k: int, size: int) -> Image.Image:
    cam_token = sample["data"][FRONT_CAMERA]
    sd = nusc.get("sample_data", cam_token)
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    rot, trans = _ego_matrix(pose)
    scale = size / (2 * BEV_RANGE_M)

    def to_px(xy_ego: np.ndarray) -> list[tuple[float, float]]:
        # ego x (forward) is up, ego y (left) is left
        return [(size / 2 - y * scale, size / 2 - x * scale) for x, y in xy_ego]

    # drivable area: sample the log's map mask on a grid of ego-frame points
    log = nusc.get("log", nusc.get("scene", sample["scene_token"])["log_token"])
    mask = nusc.get("map", log["map_token"])["mask"]
    n = size // 2
    grid = (np.arange(n) + 0.5) / n * 2 * BEV_RANGE_M - BEV_RANGE_M
    gx, gy = np.meshgrid(grid[::-1], grid[::-1], indexing="ij")  # rows: forward (top = far), cols: left..right
    pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1) @ rot.T + trans
    on = mask.is_on_mask(pts[:, 0], pts[:, 1]).reshape(n, n)
    base = np.where(on[..., None], np.array([70, 70, 76]), np.array([28, 40, 28])).astype(np.uint8)
    img = Image.fromarray(base).resize((size, size), Image.NEAREST)
    draw = ImageDraw.Draw(img)
    for ann_token in sample["anns"]:
        box = nusc.get_box(ann_token)
        box.translate(-trans)
        box.rotate(Quaternion(pose["rotation"]).inverse)
        corners = box.bottom_corners()[:2].T  # (4, 2) ego frame
        colour = _CATEGORY_COLOURS.get(box.name.split(".")[0], (200, 200, 200))
        draw.polygon(to_px(corners), outline=colour, fill=tuple(c // 2 for c in colour))
    traj = np.array([p["translation"] for p in ego_poses])
    traj_ego = (traj - trans) @ rot  # row-vector form of rot.T @ (p - t)
    for seg, colour in ((traj_ego[: k + 1], (170, 170, 170)), (traj_ego[k:], (60, 140, 255))):
        if len(seg) >= 2:
            draw.line(to_px(seg[:, :2]), fill=colour, width=2)
    ego = np.array([[2.4, 0.9], [2.4, -0.9], [-2.4, -0.9], [-2.4, 0.9]])
    draw.polygon(to_px(ego), fill=(240, 240, 240))
    return img


def render_scene_preview(dataroot: Path, version: str, scene_name: str, out_path: Path, every: int = 1) -> Path:
    """Write a preview of one scene: CAM_FRONT beside a bird's-eye view for every ``every``-th keyframe.

    Args:
        dataroot: nuScenes dataroot.
        version: its table folder name.
        scene_name: e.g. "scene-0001".
        out_path: ``.png`` for one sheet (two frames per row), ``.gif`` for an animation (2 Hz / every).
        every: keyframe stride.

    Returns:
        ``out_path``.

    Raises:
        ValueError: unknown scene, bad stride or an unsupported suffix.
    """
    from nuscenes.nuscenes import NuScenes

    out_path = Path(out_path)
    suffix = out_path.suffix.lower()
    if suffix not in (".png", ".gif"):
        raise ValueError(f"out_path must end in .png or .gif, got {out_path.name!r}")
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    scenes = {s["name"]: s for s in nusc.scene}
    if scene_name not in scenes:
        raise ValueError(f"scene {scene_name!r} is not in {dataroot}/{version} (has {len(scenes)} scenes, e.g. "
                         f"{sorted(scenes)[:3]})")
    scene = scenes[scene_name]
    samples, token = [], scene["first_sample_token"]
    while token:
        samples.append(nusc.get("sample", token))
        token = samples[-1]["next"]
    ego_poses = [nusc.get("ego_pose", nusc.get("sample_data", s["data"][FRONT_CAMERA])["ego_pose_token"])
                 for s in samples]
    frames = []
    for k in range(0, len(samples), every):
        sample = samples[k]
        cam_record = nusc.get("sample_data", sample["data"][FRONT_CAMERA])
        cam_path = path_inside(dataroot, cam_record["filename"],
                               f"{version}/sample_data.json, token {cam_record['token']!r}, field filename")
        try:
            with Image.open(cam_path) as im:
                cam = im.convert("RGB")
        except (OSError, SyntaxError, ValueError) as e:  # missing, truncated, not an image
            from kept_lib.engine.stage_api import StageInputError

            raise StageInputError(f"CAM_FRONT image {cam_path} cannot be read: {e}") from None
        cam = cam.resize((int(round(cam.width * PANEL_HEIGHT / cam.height)), PANEL_HEIGHT), Image.BILINEAR)
        bev = _bev_panel(nusc, sample, ego_poses, k, PANEL_HEIGHT)
        frame = Image.new("RGB", (cam.width + bev.width + 4, PANEL_HEIGHT), (0, 0, 0))
        frame.paste(cam, (0, 0))
        frame.paste(bev, (cam.width + 4, 0))
        speed = 0.0
        if len(samples) > 1:  # backward difference (forward at the first keyframe)
            a, b = (k - 1, k) if k > 0 else (0, 1)
            dt = (samples[b]["timestamp"] - samples[a]["timestamp"]) / 1e6
            step = np.subtract(ego_poses[b]["translation"], ego_poses[a]["translation"])[:2]
            speed = float(np.hypot(*step) / max(dt, 1e-6))
        label = f"{scene_name}  t={(sample['timestamp'] - samples[0]['timestamp']) / 1e6:4.1f}s  {speed * 3.6:5.1f} km/h"
        ImageDraw.Draw(frame).text((4, 4), label, fill=(255, 255, 255))
        frames.append(frame)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        frames[0].save(out_path, save_all=True, append_images=frames[1:], duration=int(500 * every), loop=0)
        return out_path
    cols = 2 if len(frames) > 1 else 1
    rows = (len(frames) + cols - 1) // cols
    fw, fh = frames[0].size
    sheet = Image.new("RGB", (cols * fw + (cols - 1) * 4, rows * fh + (rows - 1) * 4), (0, 0, 0))
    for i, frame in enumerate(frames):
        sheet.paste(frame, ((i % cols) * (fw + 4), (i // cols) * (fh + 4)))
    sheet.save(out_path)
    return out_path

"""The evaluation report's figures: the CAM_FRONT frame with the GT and a prediction projected through the
camera calibration, the bird's-eye view with the future agent boxes, and the per-horizon L2 and collision
charts. Each returns PNG bytes; matplotlib with the Agg backend only. The page itself is report.py.
"""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from kept_lib.evaluation.collision import ClipAgents, box_corners  # noqa: E402
from kept_lib.engine.stage_api import StageInputError  # noqa: E402

GT_COLOR, PRED_COLOR = "#1a9641", "#d7191c"
OVERLAY_COLORS = ["#2c7bb6", "#fdae61", "#984ea3", "#636363"]


# --------------------------------------------------------------------------------------------- geometry


def project_to_image(points_ego: np.ndarray, calib: dict, min_depth: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Project ego-frame points into the camera image.

    Args:
        points_ego: [P, 3] points in the ego frame (x forward, y left, z up; z = 0 is the ground).
        calib: nuScenes calibrated_sensor record: ``translation`` [3], ``rotation`` [4] (w, x, y, z,
            sensor → ego), ``camera_intrinsic`` [3, 3].
        min_depth: points closer than this (m, along the optical axis) are dropped.

    Returns:
        ([P, 2] pixel coordinates, [P] bool in front of the camera).
    """
    from nuscenes.utils.geometry_utils import view_points
    from pyquaternion import Quaternion

    R = Quaternion(calib["rotation"]).rotation_matrix  # sensor -> ego
    t = np.asarray(calib["translation"], np.float64)
    cam = R.T @ (np.asarray(points_ego, np.float64) - t).T  # (3, P) camera frame
    front = cam[2] > min_depth
    uv = view_points(cam, np.asarray(calib["camera_intrinsic"], np.float64), normalize=True)[:2].T
    return uv, front


def _with_origin(traj: np.ndarray) -> np.ndarray:
    return np.concatenate([np.zeros((1, 2)), np.asarray(traj, np.float64)], 0)


# ---------------------------------------------------------------------------------------------- figures


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def render_camera(image_path: Path, calib: dict, gt: np.ndarray, pred: np.ndarray, label: str = "KEPT") -> bytes:
    """CAM_FRONT at t0 with the GT (green) and prediction (red) waypoints on the ground plane. Returns PNG bytes."""
    from PIL import Image

    try:
        with Image.open(image_path) as im:
            img = np.asarray(im.convert("RGB"))
    except FileNotFoundError:
        raise StageInputError(f"report image {image_path} does not exist") from None
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        raise StageInputError(f"report image {image_path} is not a readable image (corrupt or truncated?): {e}") from None
    h, w = img.shape[:2]
    fig, ax = plt.subplots(figsize=(6.4, 6.4 * h / w))
    ax.imshow(img)
    # The prediction first and wide, the GT on top, dashed with a white edge: where they coincide (a good
    # prediction) both stay visible instead of the GT vanishing under the prediction's line.
    for traj, color, name, style in ((pred, PRED_COLOR, label, dict(ls="-", lw=3.5, ms=5, zorder=2)),
                                     (gt, GT_COLOR, "GT", dict(ls="--", lw=2.0, ms=4, zorder=3, mec="white"))):
        pts = _with_origin(traj)
        uv, front = project_to_image(np.c_[pts, np.zeros(len(pts))], calib)
        uv = uv[front]
        if len(uv):
            ax.plot(uv[:, 0], uv[:, 1], marker="o", color=color, label=name, **style)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.axis("off")
    ax.legend(loc="upper right", fontsize=8)
    return _png(fig)


def render_bev(agents: ClipAgents, gt: np.ndarray, preds: dict[str, np.ndarray], kept_label: str,
               ego_length: float = 4.084, ego_width: float = 1.85, ego_center_ahead: float = 1.485793) -> bytes:
    """Bird's-eye view (x forward is up, y left is left): agents at +0.5 s (solid) and +3.0 s (faint), trajectories."""
    fig, ax = plt.subplots(figsize=(4.2, 5.2))
    for t, alpha in ((0, 0.55), (len(agents.boxes) - 1, 0.18)):
        b, cats = agents.boxes[t], agents.categories[t]
        for box, cat in zip(b, cats):
            corners = box_corners(box[None])[0]
            color = "#4d4d4d" if str(cat).startswith("vehicle") else "#e08214"
            ax.add_patch(Polygon(np.c_[-corners[:, 1], corners[:, 0]], closed=True, fc=color, ec="k", alpha=alpha, lw=0.5))
    ego = box_corners(np.array([[ego_center_ahead, 0.0, 0.0, ego_length, ego_width]]))[0]
    ax.add_patch(Polygon(np.c_[-ego[:, 1], ego[:, 0]], closed=True, fc="#9ecae1", ec="#08519c", lw=1))
    # Overlays first, then the prediction, then the GT on top (dashed, white-edged markers): a GT that a
    # good prediction covers stays visible.
    lines = [(p, c, m, dict(ls="-", lw=1.2, zorder=2))
             for (m, p), c in zip(((m, p) for m, p in preds.items() if m != kept_label), OVERLAY_COLORS)]
    lines.append((preds[kept_label], PRED_COLOR, kept_label, dict(ls="-", lw=3.0, zorder=3)))
    lines.append((gt, GT_COLOR, "GT", dict(ls="--", lw=1.8, zorder=4, mec="white")))
    pts_all = [np.zeros((1, 2))]
    for traj, color, name, style in lines:
        pts = _with_origin(traj)
        pts_all.append(pts)
        ax.plot(-pts[:, 1], pts[:, 0], marker="o", color=color, ms=3, label=name, **style)
    pts_all = np.concatenate(pts_all)
    span = max(20.0, float(np.nanmax(np.abs(pts_all))) + 8.0)
    ax.set_xlim(-span / 2, span / 2)
    ax.set_ylim(-8, span)
    ax.set_aspect("equal")
    ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{-v + 0.0:g}"))  # show y (left +)
    ax.set_xlabel("y left (m)")
    ax.set_ylabel("x forward (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    return _png(fig)


def _upper_limit(curves: dict[str, np.ndarray], keep: str | None = None, floor: float = 1.0) -> tuple[float, list[str]]:
    """A y-axis top that keeps most curves readable: a method whose peak is over twice every other method's
    (stay still's 25 m beside 1-5 m) is left off the scale, unless it is ``keep`` (KEPT, the method the
    report is about, is always on it). The top is at least ``floor``. Returns (top, the methods left off)."""
    peaks = {m: float(np.nanmax(v)) for m, v in curves.items() if np.isfinite(v).any()}
    if not peaks:
        return floor, []
    ordered = sorted(peaks.values())
    off = [m for m, v in peaks.items()
           if m != keep and len(ordered) > 2 and v > 2 * ordered[-2] and v == ordered[-1]]
    top = max(v for m, v in peaks.items() if m not in off)
    return max(top * 1.15, floor), off


def _draw_per_step(ax, frame: pd.DataFrame, column: str, title: str, first: str | None) -> None:
    curves = {m: g[column].to_numpy(float) for m, g in frame.groupby("method", sort=False)}
    top, off = _upper_limit(curves, keep=first)
    for m, g in frame.groupby("method", sort=False):
        ax.plot(g["time_s"], g[column], "-o", ms=3, lw=2.8 if m == first else 1.2, label=m,
                zorder=3 if m == first else 2)
    ax.set_ylim(0, top)
    notes = ", ".join(f"{m} up to {np.nanmax(curves[m]):.1f}" for m in off)
    ax.set_title(title + (f"\n(off scale: {notes})" if notes else ""), fontsize=10)
    ax.set_xlabel("horizon (s)")
    ax.grid(alpha=0.3)


def horizon_panels(per_step: pd.DataFrame) -> list[tuple[str, str, pd.DataFrame]]:
    """The panels of the per-horizon figure as (column, title, rows): an L2 panel per distinct set of scored
    points (protocols that score the same points give the same L2 curves: drawn once, their names in the
    title), then a collision panel per protocol."""
    protocols = list(dict.fromkeys(per_step["protocol"]))
    l2_groups: list[tuple[list[str], pd.DataFrame]] = []
    for proto in protocols:
        d = per_step[per_step["protocol"] == proto]
        for names, frame in l2_groups:
            if len(frame) == len(d) and np.allclose(frame["L2"].to_numpy(float), d["L2"].to_numpy(float), equal_nan=True):
                names.append(proto)
                break
        else:
            l2_groups.append(([proto], d))
    panels = [("L2", f"L2 per step (m): {', '.join(names)}", frame) for names, frame in l2_groups]
    return panels + [("Col", f"collision per step (%): {proto} grid", per_step[per_step["protocol"] == proto])
                     for proto in protocols]


def render_horizon_charts(per_step: pd.DataFrame) -> bytes:
    """Per-step L2 (m) and collision (%) of every method as one PNG (panels: ``horizon_panels``). A method
    far above all others is left off the scale (its peak in the legend), so the methods compared stay readable."""
    panels = horizon_panels(per_step)
    first = per_step["method"].iloc[0] if len(per_step) else None  # KEPT comes first: drawn bold
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.4 * rows), squeeze=False)
    for ax, (column, title, frame) in zip(axes.flat, panels):
        _draw_per_step(ax, frame, column, title, first)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8, loc="lower center", ncol=min(5, len(labels)), bbox_to_anchor=(0.5, -0.02 * rows - 0.06))
    fig.tight_layout()
    return _png(fig)

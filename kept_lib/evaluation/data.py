"""Reading the parent artifacts of ``baselines`` and ``evaluate`` (docs/contracts.md), with checks.

Every malformed input raises ``StageInputError`` naming the file and the field.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from kept_lib.evaluation.collision import ClipAgents
from kept_lib.engine.stage_api import ArtifactView, StageInputError

N_STEPS = 6
CLIP_COLUMNS = ("clip_id", "hist_x", "hist_y", "hist_speed", "fut_x", "fut_y", "fut_valid",
                "speed_mps", "accel_forward", "accel_left", "yaw_rate")
AGENT_COLUMNS = ("clip_id", "step", "instance_token", "category", "x", "y", "width", "length", "yaw", "z", "height",
                 "lidar_x", "lidar_y", "lidar_yaw", "level_x", "level_y", "level_yaw", "yaw_diff")
#: The clips columns of the points and frame the named protocols score in (docs/evaluation.md).
LIDAR_COLUMNS = ("clip_id", "fut_lidar_x", "fut_lidar_y", "fut_sdc_x", "fut_sdc_y", "lidar_translation", "lidar_rotation")
PREDICTION_COLUMNS = ("clip_id", "pred_x", "pred_y")
RETRIEVE_COLUMNS = ("clip_id", "neighbor_ids", "neighbor_fut_x", "neighbor_fut_y")


def read_table(view: ArtifactView, relative: str, columns: Sequence[str]) -> pd.DataFrame:
    """Read ``relative`` from an artifact and check that it has ``columns`` and unique clip ids where relevant."""
    df = view.read_parquet(relative, columns)
    if "clip_id" in columns and "step" not in columns and df["clip_id"].duplicated().any():
        dup = df.loc[df["clip_id"].duplicated(), "clip_id"].iloc[0]
        raise StageInputError(f"{view.stage}/{view.key}/{relative}: duplicate clip_id {dup!r}")
    return df.reset_index(drop=True)


def list_column(df: pd.DataFrame, column: str, length: int, where: str, allow_null: bool = False) -> np.ndarray:
    """A list<float> column as a [N, length] float64 array; null rows become NaN when ``allow_null``."""
    out = np.full((len(df), length), np.nan)
    for i, v in enumerate(df[column].to_numpy()):
        if v is None or (np.isscalar(v) and pd.isna(v)):
            if allow_null:
                continue
            raise StageInputError(f"{where}: column {column!r} is null at row {i} (clip {df['clip_id'].iloc[i]!r})")
        a = np.asarray(v, dtype=np.float64)
        if a.shape != (length,):
            raise StageInputError(
                f"{where}: column {column!r} row {i} (clip {df['clip_id'].iloc[i]!r}) has shape {a.shape}, expected ({length},)"
            )
        out[i] = a
    return out


def trajectory(df: pd.DataFrame, xcol: str, ycol: str, where: str, allow_null: bool = False) -> np.ndarray:
    """Two list columns as one [N, 6, 2] array."""
    return np.stack(
        [list_column(df, xcol, N_STEPS, where, allow_null), list_column(df, ycol, N_STEPS, where, allow_null)], -1
    )


def load_clips(view: ArtifactView, subset: str) -> pd.DataFrame:
    """The clips of one subset (``{subset}.parquet``), checked against the columns this package needs."""
    return read_table(view, f"{subset}.parquet", CLIP_COLUMNS)


def gt_arrays(clips: pd.DataFrame, where: str) -> tuple[np.ndarray, np.ndarray]:
    """GT future waypoints [N, 6, 2] and validity [N, 6] of a clips table."""
    gt = trajectory(clips, "fut_x", "fut_y", where)
    valid = np.stack([np.asarray(v, bool).reshape(N_STEPS) for v in clips["fut_valid"]]) if len(clips) else np.zeros((0, N_STEPS), bool)
    return gt, valid


def load_agents(view: ArtifactView, clip_ids: Sequence[str], n_steps: int = N_STEPS) -> list[ClipAgents]:
    """``eval_agents.parquet`` grouped into one ``ClipAgents`` per clip, in ``clip_ids`` order (clips without agents: empty)."""
    df = read_table(view, "eval_agents.parquet", AGENT_COLUMNS)
    bad = df.loc[~df["step"].between(1, n_steps), "step"]
    if len(bad):
        raise StageInputError(f"clips/eval_agents.parquet: field 'step' must be 1..{n_steps}, found {bad.iloc[0]}")
    wanted = set(clip_ids)
    df = df[df["clip_id"].isin(wanted)]
    by_clip: dict[str, ClipAgents] = {}
    numeric = [c for c in AGENT_COLUMNS if c not in ("clip_id", "step", "instance_token", "category")]
    if len(df):
        values = df[numeric].to_numpy(np.float64)
        if not np.isfinite(values).all():
            r, c = np.argwhere(~np.isfinite(values))[0]
            raise StageInputError(f"{view.stage}/{view.key}/eval_agents.parquet: field {numeric[c]!r} is not finite "
                                  f"(clip {df['clip_id'].iloc[r]!r})")
    for cid, g in df.groupby("clip_id", sort=False):
        boxes, lidar, level, heights, cats = [], [], [], [], []
        for t in range(1, n_steps + 1):
            s = g[g["step"] == t]
            boxes.append(s[["x", "y", "yaw", "length", "width"]].to_numpy(np.float64))
            lidar.append(s[["lidar_x", "lidar_y", "lidar_yaw", "length", "width"]].to_numpy(np.float64))
            level.append(s[["level_x", "level_y", "level_yaw", "length", "width"]].to_numpy(np.float64))
            heights.append(s[["z", "height", "yaw_diff"]].to_numpy(np.float64))
            cats.append(s["category"].to_numpy(object))
        by_clip[str(cid)] = ClipAgents(tuple(boxes), tuple(cats), tuple(lidar), tuple(level), tuple(heights))
    return [by_clip.get(c, ClipAgents.empty(n_steps)) for c in clip_ids]


def load_lidar_frames(view: ArtifactView, subset: str, clip_ids: Sequence[str], valid: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """The named protocols' points and frames of ``clip_ids`` from ``{subset}.parquet`` (``LIDAR_COLUMNS``).

    Args:
        view: the clips artifact. subset: the file stem. clip_ids: N clips, in this order.
        valid: [N, 6] GT validity (the GT LiDAR points must be finite where it is True).

    Returns:
        (t0 LIDAR_TOP translation [N, 3] and rotation matrix [N, 3, 3], sensor → ego; the GT points by
        ``trajectory_point``: ``future_lidar_origin`` and ``uniad_sdc_box``, each [N, 6, 2] in the t0 LiDAR
        frame, NaN where not valid).

    Raises:
        StageInputError: a clip is missing, a field has the wrong shape, a value is not finite or a quaternion
            is zero (naming the file, field and clip).
    """
    from kept_lib.clips.geometry import quaternion_to_matrix

    where = f"clips/{view.key}/{subset}.parquet"
    df = read_table(view, f"{subset}.parquet", LIDAR_COLUMNS).set_index("clip_id")
    missing = [c for c in clip_ids if c not in df.index]
    if missing:
        raise StageInputError(f"{where}: no row for {len(missing)} clips, e.g. {missing[0]!r}")
    df = df.loc[list(clip_ids)].reset_index()
    translation = list_column(df, "lidar_translation", 3, where)
    quat = list_column(df, "lidar_rotation", 4, where)
    gt = {"future_lidar_origin": trajectory(df, "fut_lidar_x", "fut_lidar_y", where),
          "uniad_sdc_box": trajectory(df, "fut_sdc_x", "fut_sdc_y", where)}
    valid = np.asarray(valid, bool)
    for name, bad in (("lidar_translation", ~np.isfinite(translation).all(1)),
                      ("lidar_rotation", ~np.isfinite(quat).all(1) | (np.linalg.norm(np.nan_to_num(quat), axis=1) == 0)),
                      ("fut_lidar_x/fut_lidar_y", (~np.isfinite(gt["future_lidar_origin"]).all(-1) & valid).any(1)),
                      ("fut_sdc_x/fut_sdc_y", (~np.isfinite(gt["uniad_sdc_box"]).all(-1) & valid).any(1))):
        if bad.any():
            raise StageInputError(f"{where}: field {name!r} is not finite (or a zero quaternion) for clip "
                                  f"{clip_ids[int(np.flatnonzero(bad)[0])]!r}")
    return translation, quaternion_to_matrix(quat), {k: np.where(valid[..., None], v, np.nan) for k, v in gt.items()}


def front_calibrations(dataroot: Path, version: str, filenames: Sequence[str]) -> dict[str, dict]:
    """Camera calibration of given CAM_FRONT sample_data files, read from the nuScenes tables.

    Args:
        dataroot: nuScenes dataroot.
        version: table folder, e.g. ``v1.0-mini``.
        filenames: sample_data filenames relative to the dataroot (a clip's ``front_paths[-1]``).

    Returns:
        filename -> ``{"translation": [3], "rotation": [4] (w, x, y, z), "camera_intrinsic": [3, 3]}``
        (sensor → ego); files that are not in ``sample_data`` are absent.
    """
    table_dir = Path(dataroot) / version
    try:
        with open(table_dir / "sample_data.json", encoding="utf-8") as f:
            sample_data = json.load(f)
        with open(table_dir / "calibrated_sensor.json", encoding="utf-8") as f:
            calib = {r["token"]: r for r in json.load(f)}
    except (OSError, json.JSONDecodeError) as e:
        raise StageInputError(f"dataset tables under {table_dir}: {e}") from e
    wanted = set(filenames)
    out = {}
    for r in sample_data:
        if r.get("filename") in wanted:
            cs = calib.get(r["calibrated_sensor_token"])
            if cs is None:
                raise StageInputError(f"{table_dir}/calibrated_sensor.json: no token {r['calibrated_sensor_token']!r}")
            out[r["filename"]] = {k: cs[k] for k in ("translation", "rotation", "camera_intrinsic")}
    return out


def neighbour_futures(view: ArtifactView, subset: str, clip_ids: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """The retrieved neighbours' futures of ``clip_ids`` from the retrieve artifact's ``{subset}.parquet``.

    Returns:
        (x, y): [N, K, 6] each, best neighbour first, K the smallest neighbour count over the clips.
    """
    where = f"retrieve/{view.key}/{subset}.parquet"
    df = read_table(view, f"{subset}.parquet", RETRIEVE_COLUMNS).set_index("clip_id")
    missing = [c for c in clip_ids if c not in df.index]
    if missing:
        raise StageInputError(f"{where}: no neighbours for {len(missing)} clips, e.g. {missing[0]!r}")
    df = df.loc[clip_ids]
    out = []
    for col in ("neighbor_fut_x", "neighbor_fut_y"):
        rows = []
        for cid, v in zip(clip_ids, df[col]):
            a = np.asarray([np.asarray(r, np.float64) for r in v]) if v is not None and len(v) else np.zeros((0, 6))
            if a.ndim != 2 or a.shape[1] != 6 or len(a) == 0:
                raise StageInputError(f"{where}: field {col!r} of clip {cid!r} must be [K >= 1][6], got {a.shape}")
            rows.append(a)
        k = min(len(r) for r in rows)
        out.append(np.stack([r[:k] for r in rows]))
    return out[0], out[1]

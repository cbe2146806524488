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
from kept_lib.engine.context import ArtifactView, StageInputError

N_STEPS = 6
CLIP_COLUMNS = ("clip_id", "hist_x", "hist_y", "hist_speed", "fut_x", "fut_y", "fut_valid",
                "speed_mps", "accel_forward", "accel_left", "yaw_rate")
AGENT_COLUMNS = ("clip_id", "step", "instance_token", "category", "x", "y", "width", "length", "yaw")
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
    for cid, g in df.groupby("clip_id", sort=False):
        boxes, cats = [], []
        for t in range(1, n_steps + 1):
            s = g[g["step"] == t]
            boxes.append(s[["x", "y", "yaw", "length", "width"]].to_numpy(np.float64))
            cats.append(s["category"].to_numpy(object))
        by_clip[str(cid)] = ClipAgents(tuple(boxes), tuple(cats))
    return [by_clip.get(c, ClipAgents.empty(n_steps)) for c in clip_ids]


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

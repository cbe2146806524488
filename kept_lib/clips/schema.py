"""Explicit pyarrow schemas of the clips artifact, with a schema version in the Parquet metadata.

Three table kinds (docs/contracts.md, section *clips*):

- ``clips``: one row per clip (``encoder.parquet`` ... ``test.parquet``, ``finetune_sft.parquet``);
- ``eval_agents``: annotated agents at each future keyframe, in the clip's t0 ego frame;
- ``vqa_objects``: objects visible in CAM_FRONT at t0, the source rows of Stage A's spatial VQA.

Writers build tables column-wise from numpy (no per-row Python); readers check the schema name and
version stored under the ``kept.schema`` / ``kept.schema_version`` metadata keys, so a file written
by an older layout fails loudly instead of being misread.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from kept_lib.dataset.constants import FUTURE_TIMES_S, HISTORY_TIMES_S, SURROUND_CAMERAS
from kept_lib.engine.stage_api import StageInputError

#: Bump on any change of column names, types or meaning.
SCHEMA_VERSION = "2"
N_FRONT = len(HISTORY_TIMES_S)  # CAM_FRONT frames (and history poses) per clip, t0-3.0 ... t0
N_FUTURE = len(FUTURE_TIMES_S)  # future waypoints, +0.5 ... +3.0 s

_F64 = pa.float64()

CLIPS_SCHEMA = pa.schema(
    [
        pa.field("clip_id", pa.string(), nullable=False),
        pa.field("subset", pa.string(), nullable=False),
        pa.field("scene_name", pa.string(), nullable=False),
        pa.field("scene_token", pa.string(), nullable=False),
        pa.field("sample_token", pa.string(), nullable=False),
        pa.field("t0_timestamp", pa.int64(), nullable=False),
        pa.field("front_paths", pa.list_(pa.string(), N_FRONT), nullable=False),
        pa.field("surround_paths", pa.list_(pa.string(), len(SURROUND_CAMERAS)), nullable=False),
        pa.field("hist_x", pa.list_(_F64, N_FRONT), nullable=False),
        pa.field("hist_y", pa.list_(_F64, N_FRONT), nullable=False),
        pa.field("hist_speed", pa.list_(_F64, N_FRONT), nullable=False),
        pa.field("fut_x", pa.list_(_F64, N_FUTURE), nullable=False),  # NaN where fut_valid is False
        pa.field("fut_y", pa.list_(_F64, N_FUTURE), nullable=False),
        pa.field("fut_speed", pa.list_(_F64, N_FUTURE), nullable=False),
        pa.field("fut_valid", pa.list_(pa.bool_(), N_FUTURE), nullable=False),
        pa.field("speed_mps", _F64, nullable=False),
        pa.field("speed_kmh", _F64, nullable=False),
        pa.field("accel_forward", _F64, nullable=False),
        pa.field("accel_left", _F64, nullable=False),
        pa.field("yaw_rate", _F64, nullable=False),
        pa.field("nav_command", pa.string(), nullable=True),  # null when navigation is "none"
        pa.field("nav_x", _F64, nullable=True),  # null unless navigation is "waypoint"
        pa.field("nav_y", _F64, nullable=True),
        # The points and frame the nuScenes planning protocols score in (docs/evaluation.md): the future
        # ego heading in the t0 ego frame, the future LIDAR_TOP origins in the t0 LIDAR_TOP frame (x right,
        # y forward; NaN where fut_valid is False) from the true future poses and each sample's own
        # calibration, and that t0 calibration (sensor -> ego) to carry a planner's rear-axle output there.
        pa.field("fut_yaw", pa.list_(_F64, N_FUTURE), nullable=False),  # rad, NaN where fut_valid is False
        pa.field("fut_lidar_x", pa.list_(_F64, N_FUTURE), nullable=False),
        pa.field("fut_lidar_y", pa.list_(_F64, N_FUTURE), nullable=False),
        pa.field("fut_sdc_x", pa.list_(_F64, N_FUTURE), nullable=False),  # UniAD's point: its pseudo ego box's bottom centre
        pa.field("fut_sdc_y", pa.list_(_F64, N_FUTURE), nullable=False),
        pa.field("lidar_translation", pa.list_(_F64, 3), nullable=False),  # m, LIDAR_TOP in the t0 ego frame
        pa.field("lidar_rotation", pa.list_(_F64, 4), nullable=False),  # quaternion (w, x, y, z), sensor -> ego
    ]
)

EVAL_AGENTS_SCHEMA = pa.schema(
    [
        pa.field("clip_id", pa.string(), nullable=False),
        pa.field("step", pa.int8(), nullable=False),  # 1..6 = +0.5 ... +3.0 s
        pa.field("instance_token", pa.string(), nullable=False),
        pa.field("category", pa.string(), nullable=False),  # full nuScenes name, e.g. vehicle.car
        pa.field("x", _F64, nullable=False),  # box centre, t0 ego frame, m
        pa.field("y", _F64, nullable=False),
        pa.field("width", _F64, nullable=False),
        pa.field("length", _F64, nullable=False),
        pa.field("yaw", _F64, nullable=False),  # heading of the box's length axis in the t0 frame, rad
        pa.field("z", _F64, nullable=False),  # box centre height in the t0 ego frame, m
        pa.field("height", _F64, nullable=False),  # box height, m
        # The same box in the frames the official protocols draw their grids in: the t0 LIDAR_TOP frame
        # (UniAD, VAD: x right, y forward; the devkit's yaw_pitch_roll[0] there) and the t0 ego frame turned
        # by the ego yaw only (ST-P3's label frame).
        pa.field("lidar_x", _F64, nullable=False),
        pa.field("lidar_y", _F64, nullable=False),
        pa.field("lidar_yaw", _F64, nullable=False),
        pa.field("level_x", _F64, nullable=False),
        pa.field("level_y", _F64, nullable=False),
        pa.field("level_yaw", _F64, nullable=False),
        pa.field("yaw_diff", _F64, nullable=False),  # global box heading minus t0 ego heading (the KEPT authors' box yaw)
    ]
)

VQA_OBJECTS_SCHEMA = pa.schema(
    [
        pa.field("clip_id", pa.string(), nullable=False),
        pa.field("sample_token", pa.string(), nullable=False),
        pa.field("instance_token", pa.string(), nullable=False),
        pa.field("category", pa.string(), nullable=False),
        pa.field("width", _F64, nullable=False),
        pa.field("length", _F64, nullable=False),
        pa.field("height", _F64, nullable=False),
        pa.field("distance", _F64, nullable=False),  # horizontal, ego (at the CAM_FRONT time) to box centre, m
        pa.field("box2d_x0", _F64, nullable=False),  # CAM_FRONT pixels, clipped to the image
        pa.field("box2d_y0", _F64, nullable=False),
        pa.field("box2d_x1", _F64, nullable=False),
        pa.field("box2d_y1", _F64, nullable=False),
        pa.field("visibility", pa.int8(), nullable=False),  # nuScenes visibility level 1..4
    ]
)

SCHEMAS: dict[str, pa.Schema] = {
    "clips": CLIPS_SCHEMA,
    "eval_agents": EVAL_AGENTS_SCHEMA,
    "vqa_objects": VQA_OBJECTS_SCHEMA,
}


def _column_array(values: Any, field: pa.Field) -> pa.Array:
    """One Arrow column from a numpy array; 2-D arrays become fixed-size lists without a row loop."""
    if pa.types.is_fixed_size_list(field.type):
        arr = np.asarray(values)
        width = field.type.list_size
        if arr.ndim != 2 or arr.shape[1] != width:
            raise ValueError(f"column {field.name!r} needs shape (N, {width}), got {arr.shape}")
        flat = pa.array(arr.reshape(-1), type=field.type.value_type)
        return pa.FixedSizeListArray.from_arrays(flat, width)
    if isinstance(values, pa.Array):
        return values.cast(field.type)
    arr = np.asarray(values)
    if pa.types.is_floating(field.type) and field.nullable:
        # NaN means "null" for the nullable float columns (nav_x, nav_y) so readers see None, not NaN.
        return pa.array(arr, type=field.type, from_pandas=True)
    if arr.dtype.kind in "OUT":
        return pa.array(arr.tolist() if arr.dtype.kind != "O" else arr, type=field.type, from_pandas=True)
    return pa.array(arr, type=field.type)


def build_table(kind: str, columns: dict[str, Any]) -> pa.Table:
    """Build a table of the given kind from columns (numpy arrays, 2-D for the list columns).

    Args:
        kind: ``"clips"``, ``"eval_agents"`` or ``"vqa_objects"``.
        columns: column name to values; must hold exactly the schema's columns.

    Returns:
        A table with the explicit schema and the schema name and version in its metadata.

    Raises:
        ValueError: a column is missing, extra, or of the wrong shape.
    """
    schema = SCHEMAS[kind]
    missing = [n for n in schema.names if n not in columns]
    extra = [n for n in columns if n not in schema.names]
    if missing or extra:
        raise ValueError(f"{kind} table: missing columns {missing}, unexpected columns {extra}")
    arrays = [_column_array(columns[f.name], f) for f in schema]
    meta = {b"kept.schema": kind.encode(), b"kept.schema_version": SCHEMA_VERSION.encode()}
    return pa.Table.from_arrays(arrays, schema=schema.with_metadata(meta))


def write_table(kind: str, columns: dict[str, Any], path: Path) -> int:
    """Write ``columns`` as a Parquet file of the given kind; returns the number of rows."""
    table = build_table(kind, columns)
    pq.write_table(table, path, compression="zstd")
    return table.num_rows


def read_table(path: Path | str, kind: str) -> pa.Table:
    """Read a Parquet file and check its schema name, version and columns.

    Raises:
        StageInputError: the file is missing, or was written with another schema kind or version.
    """
    path = Path(path)
    if not path.exists():
        raise StageInputError(f"{kind} file {path} does not exist")
    table = pq.read_table(path)
    meta = table.schema.metadata or {}
    got_kind = meta.get(b"kept.schema", b"").decode()
    got_version = meta.get(b"kept.schema_version", b"").decode()
    if got_kind != kind:
        raise StageInputError(f"{path}: schema kind {got_kind!r} in its metadata, expected {kind!r}")
    if got_version != SCHEMA_VERSION:
        raise StageInputError(
            f"{path}: schema version {got_version!r}, this code reads version {SCHEMA_VERSION!r}; "
            "re-run the clips stage"
        )
    expected = SCHEMAS[kind]
    if not table.schema.remove_metadata().equals(expected.remove_metadata()):
        raise StageInputError(f"{path}: columns {table.schema.names} do not match the {kind} schema v{SCHEMA_VERSION}")
    return table


def read_clips(path: Path | str) -> pd.DataFrame:
    """Read a clips Parquet file (``val.parquet`` etc.) into a DataFrame, checking the schema version.

    List columns come back as one numpy array per row; use :func:`stack_column` for an ``(N, T)`` array.
    """
    return read_table(path, "clips").to_pandas()


def read_eval_agents(path: Path | str) -> pd.DataFrame:
    """Read ``eval_agents.parquet``, checking the schema version."""
    return read_table(path, "eval_agents").to_pandas()


def read_vqa_objects(path: Path | str) -> pd.DataFrame:
    """Read ``vqa_objects.parquet``, checking the schema version."""
    return read_table(path, "vqa_objects").to_pandas()


def stack_column(df: pd.DataFrame, column: str) -> np.ndarray:
    """A fixed-size list column as one ``(N, T)`` numpy array (e.g. ``fut_x`` -> ``(N, 6)``)."""
    if len(df) == 0:
        width = CLIPS_SCHEMA.field(column).type.list_size
        return np.zeros((0, width))
    return np.stack(df[column].to_numpy())


class EmptySubsetError(StageInputError):
    """A stage needs clips from a subset that the split / clips stages left empty."""


def require_clips(df: pd.DataFrame, view: Any, file: str, consumer: str) -> pd.DataFrame:
    """Return ``df`` if it has rows, else raise an :class:`EmptySubsetError` naming the subset and why.

    Call it where a stage reads the clips it cannot work without (training sets, the kb, the
    evaluation subset), so an empty subset stops the run with the subset's name instead of a crash
    deep inside k-means or training.

    Args:
        df: the rows read from ``file``.
        view: the clips artifact (``ArtifactView``) the file comes from.
        file: its file name, e.g. ``"finetune.parquet"``.
        consumer: the stage that needs it.

    Raises:
        EmptySubsetError: ``df`` is empty; the message names the file, the subset, its split scene
            count where known, and the settings to change.
    """
    if len(df):
        return df
    stem = file.removesuffix(".parquet")
    subset = "finetune" if stem == "finetune_sft" else stem
    summary = getattr(view, "summary", {}) or {}
    short = (summary.get("short_scenes") or {}).get(subset)
    skipped = (summary.get("skipped_missing_image") or {}).get(stem, 0) + (
        summary.get("skipped_corrupt_image") or {}).get(stem, 0)
    why = []
    if short:
        why.append(f"{short} of its scenes are too short for a 13-keyframe clip")
    if skipped:
        why.append(f"{skipped} clips were skipped for missing or corrupt images")
    reason = f" ({'; '.join(why)})" if why else ""
    raise EmptySubsetError(
        f"stage {consumer!r} needs the {subset!r} clips, but {getattr(view, 'stage', 'clips')}/"
        f"{str(getattr(view, 'key', ''))[:12]}/{file} has no rows{reason}: give subset {subset!r} scenes "
        f"(split.proportions.{subset} > 0 and enough train scenes for every subset with a weight; "
        "see the split artifact's empty_subsets)"
    )

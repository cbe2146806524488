"""Parquet schema: explicit types, version in the metadata, round trip, loud failures."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from kept_lib.clips.schema import (
    CLIPS_SCHEMA,
    SCHEMA_VERSION,
    build_table,
    read_clips,
    read_eval_agents,
    stack_column,
    write_table,
)
from kept_lib.engine.stage_api import StageInputError


def _clip_columns(n, rng):
    strs = np.array([f"s{i}" for i in range(n)], dtype=object)
    return {
        "clip_id": strs, "subset": np.full(n, "val", dtype=object), "scene_name": strs, "scene_token": strs,
        "sample_token": strs, "t0_timestamp": rng.randint(0, 10**9, n).astype(np.int64),
        "front_paths": np.array([[f"f{i}_{k}" for k in range(7)] for i in range(n)], dtype=object),
        "surround_paths": np.array([[f"c{i}_{k}" for k in range(6)] for i in range(n)], dtype=object),
        "hist_x": rng.normal(size=(n, 7)), "hist_y": rng.normal(size=(n, 7)), "hist_speed": rng.normal(size=(n, 7)),
        "fut_x": rng.normal(size=(n, 6)), "fut_y": rng.normal(size=(n, 6)), "fut_speed": rng.normal(size=(n, 6)),
        "fut_valid": rng.rand(n, 6) > 0.3, "speed_mps": rng.rand(n), "speed_kmh": rng.rand(n),
        "accel_forward": rng.rand(n), "accel_left": rng.rand(n), "yaw_rate": rng.rand(n),
        "nav_command": np.array(["TURN LEFT", None, "KEEP FORWARD", "TURN RIGHT", None][:n], dtype=object),
        "nav_x": np.array([1.0, np.nan, 2.0, 3.0, np.nan][:n]), "nav_y": np.array([1.0, np.nan, 2.0, 3.0, np.nan][:n]),
        "fut_yaw": rng.normal(size=(n, 6)), "fut_lidar_x": rng.normal(size=(n, 6)), "fut_lidar_y": rng.normal(size=(n, 6)),
        "fut_sdc_x": rng.normal(size=(n, 6)), "fut_sdc_y": rng.normal(size=(n, 6)),
        "lidar_translation": rng.normal(size=(n, 3)), "lidar_rotation": rng.normal(size=(n, 4)),
    }


def test_round_trip_keeps_values_types_and_version(tmp_path):
    rng = np.random.RandomState(0)
    cols = _clip_columns(5, rng)
    path = tmp_path / "val.parquet"
    assert write_table("clips", cols, path) == 5
    meta = pq.read_schema(path).metadata
    assert meta[b"kept.schema_version"] == SCHEMA_VERSION.encode()
    assert pq.read_schema(path).remove_metadata().equals(CLIPS_SCHEMA)
    df = read_clips(path)
    assert list(df.columns) == CLIPS_SCHEMA.names
    for k in ("hist_x", "fut_y", "fut_valid"):
        np.testing.assert_array_equal(stack_column(df, k), cols[k])
    assert list(df["front_paths"].iloc[2]) == list(cols["front_paths"][2])
    assert pd.isna(df["nav_command"].iloc[1]) and df["nav_command"].iloc[0] == "TURN LEFT"
    assert np.isnan(df["nav_x"].iloc[1]) and df["nav_x"].iloc[3] == 3.0
    assert pq.read_table(path).column("nav_x").null_count == 2  # NaN stored as null, not as NaN
    np.testing.assert_array_equal(df["t0_timestamp"].to_numpy(), cols["t0_timestamp"])


def test_empty_table_round_trips(tmp_path):
    cols = {k: v[:0] for k, v in _clip_columns(5, np.random.RandomState(1)).items()}
    write_table("clips", cols, tmp_path / "e.parquet")
    df = read_clips(tmp_path / "e.parquet")
    assert len(df) == 0 and stack_column(df, "fut_x").shape == (0, 6)


def test_wrong_shape_or_missing_column_raises():
    cols = _clip_columns(3, np.random.RandomState(2))
    bad = dict(cols, fut_x=np.zeros((3, 5)))
    with pytest.raises(ValueError, match="fut_x.*\\(N, 6\\)"):
        build_table("clips", bad)
    with pytest.raises(ValueError, match="missing columns \\['yaw_rate'\\]"):
        build_table("clips", {k: v for k, v in cols.items() if k != "yaw_rate"})


def test_reader_refuses_other_version_kind_or_layout(tmp_path):
    table = build_table("clips", _clip_columns(3, np.random.RandomState(3)))
    old = tmp_path / "old.parquet"
    pq.write_table(table.replace_schema_metadata({b"kept.schema": b"clips", b"kept.schema_version": b"0"}), old)
    with pytest.raises(StageInputError, match="schema version '0'"):
        read_clips(old)
    with pytest.raises(StageInputError, match="expected 'eval_agents'"):
        read_eval_agents(tmp_path / "old.parquet")
    plain = tmp_path / "plain.parquet"
    pq.write_table(pa.table({"clip_id": ["a"]}), plain)
    with pytest.raises(StageInputError, match="schema kind ''"):
        read_clips(plain)
    with pytest.raises(StageInputError, match="does not exist"):
        read_clips(tmp_path / "nope.parquet")

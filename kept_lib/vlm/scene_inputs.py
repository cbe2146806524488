"""What a prompt says about one clip (``SceneInputs``), read from a clips-table row with its images.

The row schema is the clips artifact's (docs/contracts.md); a missing or malformed field or image file
raises ``StageInputError`` naming it. Images come through ``load_image`` (or an ``ImageCache``), resized
to ``VLMConfig.image_size``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from kept_lib.dataset.constants import HISTORY_TIMES_S, SURROUND_CAMERAS
from kept_lib.dataset.paths import RootedPaths
from kept_lib.engine.stage_api import StageInputError
from kept_lib.vlm.caches import ImageCache
from kept_lib.vlm.images import load_image

@dataclass
class SceneInputs:
    """Everything the prompt says about one clip (units: m, m/s, m/s^2, rad/s; t0 ego frame).

    Attributes:
        front_images: 7 CAM_FRONT frames t0-3.0 ... t0, oldest first, already resized; None = text only.
        surround_images: 6 cameras at t0 in SURROUND_CAMERAS order, or None.
        hist_x, hist_y, hist_speed_mps: (7,) past poses t0-3.0 ... t0 (last is 0, 0, current speed).
        speed_mps, accel_forward, accel_left, yaw_rate: ego status at t0.
        nav_command: high-level command string; nav_x, nav_y: waypoint in the t0 frame or None.
        future: (x, y, speed_mps), each (6,), at +0.5 ... +3.0 s, or None (unknown / not to be shown).
        clip_id: the clip's id (for bookkeeping; not shown to the model).
    """

    front_images: list[Image.Image] | None
    surround_images: list[Image.Image] | None
    hist_x: np.ndarray
    hist_y: np.ndarray
    hist_speed_mps: np.ndarray
    speed_mps: float
    accel_forward: float
    accel_left: float
    yaw_rate: float
    nav_command: str
    nav_x: float | None = None
    nav_y: float | None = None
    future: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    clip_id: str = ""


def _floats(row: Mapping[str, Any], name: str, n: int) -> np.ndarray:
    if name not in row:
        raise StageInputError(f"clip row has no field {name!r}")
    try:
        a = np.asarray(row[name], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise StageInputError(f"clip row field {name!r} is not a list of numbers") from None
    if a.shape != (n,):
        raise StageInputError(f"clip row field {name!r} must have {n} values, got {a.shape[0]}")
    return a


def _scalar(row: Mapping[str, Any], name: str, nullable: bool = False) -> float | None:
    if name not in row:
        raise StageInputError(f"clip row has no field {name!r}")
    v = row[name]
    if v is None or (isinstance(v, float) and math.isnan(v)):
        if nullable:
            return None
        raise StageInputError(f"clip row field {name!r} is null")
    try:
        return float(v)
    except (TypeError, ValueError):
        raise StageInputError(f"clip row field {name!r} is not a number: {v!r}") from None


def _command(v: Any) -> str:
    """nav_command, with null (pandas None / NaN) meaning "none"."""
    if v is None or (isinstance(v, float) and math.isnan(v)) or not str(v).strip():
        return "none"
    return str(v)


def scene_from_clip_row(
    row: Mapping[str, Any],
    dataroot: Path,
    image_size: tuple[int, int],
    load_surround: bool = False,
    *,
    load_front: bool = True,
    with_future: bool = True,
    image_cache: ImageCache | None = None,
) -> SceneInputs:
    """Build the prompt inputs of one clip from a clips-table row (docs/contracts.md schema).

    Args:
        row: one row of a clips parquet (a dict or a pandas Series).
        dataroot: the nuScenes dataroot the row's image paths are relative to.
        image_size: (width, height) every image is resized to (``VLMConfig.image_size``).
        load_surround: also load the 6 surround cameras at t0 (Stage B).
        load_front: load the 7 front frames (False: front_images None).
        with_future: fill ``future`` from fut_x / fut_y / fut_speed (False, or absent columns: None).
        image_cache: reuse decoded images across calls.

    Raises:
        StageInputError: a field is missing or malformed, or an image file is missing (message names it).
    """
    rooted = RootedPaths(dataroot)

    def _load(rel: str, field: str) -> Image.Image:
        p = rooted.join(rel, f"clip {row.get('clip_id')!r}, field {field}")
        return image_cache.get(p, image_size) if image_cache is not None else load_image(p, image_size)

    def _images(field: str, expected: int) -> list[Image.Image]:
        if field not in row:
            raise StageInputError(f"clip row has no field '{field}'")
        paths = list(row[field])
        if len(paths) != expected:
            raise StageInputError(f"clip row field '{field}' must have {expected} paths, got {len(paths)}")
        return [_load(p, field) for p in paths]

    front = _images("front_paths", len(HISTORY_TIMES_S)) if load_front else None
    surround = _images("surround_paths", len(SURROUND_CAMERAS)) if load_surround else None
    future = None
    if with_future and "fut_x" in row:
        future = (_floats(row, "fut_x", 6), _floats(row, "fut_y", 6), _floats(row, "fut_speed", 6))
    nav_x = _scalar(row, "nav_x", nullable=True) if "nav_x" in row else None
    nav_y = _scalar(row, "nav_y", nullable=True) if "nav_y" in row else None
    if (nav_x is None) != (nav_y is None):
        nav_x = nav_y = None
    return SceneInputs(
        front_images=front,
        surround_images=surround,
        hist_x=_floats(row, "hist_x", 7),
        hist_y=_floats(row, "hist_y", 7),
        hist_speed_mps=_floats(row, "hist_speed", 7),
        speed_mps=_scalar(row, "speed_mps"),
        accel_forward=_scalar(row, "accel_forward"),
        accel_left=_scalar(row, "accel_left"),
        yaw_rate=_scalar(row, "yaw_rate"),
        nav_command=_command(row.get("nav_command")),
        nav_x=nav_x,
        nav_y=nav_y,
        future=future,
        clip_id=str(row.get("clip_id", "")),
    )

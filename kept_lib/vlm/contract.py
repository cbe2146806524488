"""The output contract: the model's answer is one JSON object with the 6 future ego poses.

Format (reference notes §3, kept verbatim for compatibility with KEPT)::

    {"0.5 seconds": {"x": 1.2, "y": -0.3, "velocity": 23.4}, "1.0 seconds": {...}, ..., "3.0 seconds": {...}}

x forward and y left in metres in the t0 ego frame (origin at the ego pose of the current keyframe),
velocity in km/h, every number with exactly one decimal. ``format_trajectory`` writes the one canonical
spelling (single line, ``", "`` / ``": "`` separators), which is also the exact language the constrained
decoder (``kept_lib.vlm.constrained``) accepts. ``parse_trajectory`` reads it back tolerantly and never
raises: a failure is a ``ParseResult`` with a typed reason. A number outside the plausible range
(``ValueBounds``: |x|, |y| <= 180 m, velocity 0..216 km/h by default) is a failure too (``out_of_range``).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np

from kept_lib.dataset.constants import FUTURE_TIMES_S
from kept_lib.vlm.config import CONTRACT_MAX_ABS, ValueBounds

#: The JSON keys, in order: one pose per future time (``FUTURE_TIMES_S``).
HORIZON_KEYS: tuple[str, ...] = tuple(f"{h:.1f} seconds" for h in FUTURE_TIMES_S)
#: Fields of one pose, in order.
POSE_FIELDS: tuple[str, ...] = ("x", "y", "velocity")
#: Largest magnitude a number may have: 3 integer digits (the constrained decoder's bound).
MAX_ABS_VALUE = CONTRACT_MAX_ABS
KMH_PER_MPS = 3.6


class FailureReason(str, Enum):
    """Why a generation is not a trajectory."""

    EMPTY = "empty"  # no text at all (or only whitespace)
    NO_JSON = "no_json"  # no '{' anywhere
    TRUNCATED = "truncated"  # an object opens but never closes (ran out of tokens)
    BAD_JSON = "bad_json"  # a brace-balanced object that is not JSON even after repairs
    MISSING_KEY = "missing_key"  # a horizon or one of x / y / velocity is absent
    WRONG_COUNT = "wrong_count"  # horizons other than the six expected ones, or a list of the wrong length
    BAD_NUMBER = "bad_number"  # a value that is not a finite number
    OUT_OF_RANGE = "out_of_range"  # a finite number outside the plausible range (ValueBounds)


@dataclass(frozen=True)
class ParseResult:
    """Outcome of parsing one generation.

    Attributes:
        ok: True when a full 6-pose trajectory was read.
        x, y: metres, t0 ego frame, shape (6,), or None on failure.
        speed_mps: m/s (converted from the contract's km/h), shape (6,), or None on failure.
        reason: None when ok, else why not.
        detail: a short human-readable note on the failure ("" when ok).
    """

    ok: bool
    x: np.ndarray | None = None
    y: np.ndarray | None = None
    speed_mps: np.ndarray | None = None
    reason: FailureReason | None = None
    detail: str = ""


def _fmt(v: float, lo: float = -MAX_ABS_VALUE) -> str:
    if not math.isfinite(v):
        raise ValueError(f"trajectory value must be finite, got {v}")
    v = min(max(float(v), lo), MAX_ABS_VALUE)
    s = f"{v:.1f}"
    return "0.0" if s == "-0.0" else s


def format_trajectory(x: Sequence[float], y: Sequence[float], speed_mps: Sequence[float]) -> str:
    """The contract text of one future trajectory.

    Args:
        x, y: (6,) positions in metres at FUTURE_TIMES_S, t0 ego frame (x forward, y left).
        speed_mps: (6,) speeds in m/s; written in km/h.

    Returns:
        The canonical single-line JSON object (values clamped to +-999.9, speed to >= 0).

    Raises:
        ValueError: wrong lengths or non-finite values.
    """
    x, y, s = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (x, y, speed_mps))
    if not (len(x) == len(y) == len(s) == len(FUTURE_TIMES_S)):
        raise ValueError(f"x, y, speed_mps must each have {len(FUTURE_TIMES_S)} values, got {len(x)}, {len(y)}, {len(s)}")
    parts = []
    for key, xi, yi, si in zip(HORIZON_KEYS, x, y, s):
        parts.append(f'"{key}": {{"x": {_fmt(xi)}, "y": {_fmt(yi)}, "velocity": {_fmt(si * KMH_PER_MPS, lo=0.0)}}}')
    return "{" + ", ".join(parts) + "}"


# ----------------------------------------------------------------------------------------------- parsing

_FENCE = re.compile(r"```(?:json|JSON)?\s*(.*?)```", re.S)
_TRAILING_COMMA = re.compile(r",\s*([}\]])")
_KEY_NUMBER = re.compile(r"^\s*([+-]?\d+(?:\.\d+)?)\s*(?:s|sec|secs|second|seconds)?\s*$", re.I)


def _extract_object(text: str) -> tuple[str | None, FailureReason | None]:
    """First brace-balanced {...} in text (string-aware), or a failure reason."""
    start = text.find("{")
    if start < 0:
        return None, FailureReason.NO_JSON
    depth, in_str, quote, esc = 0, False, "", False
    for i in range(start, len(text)):
        c = text[i]
        if in_str:
            if esc:
                esc = False
            elif c == "\\":
                esc = True
            elif c == quote:
                in_str = False
        elif c in "\"'":
            in_str, quote = True, c
        elif c == "{":
            depth += 1
        elif c == "}":
            depth -= 1
            if depth == 0:
                return text[start : i + 1], None
    return None, FailureReason.TRUNCATED


def _loads_tolerant(obj_text: str) -> object | None:
    candidates = [obj_text, _TRAILING_COMMA.sub(r"\1", obj_text)]
    if "'" in obj_text:
        swapped = _TRAILING_COMMA.sub(r"\1", obj_text.replace("'", '"'))
        candidates.append(swapped)
    for c in candidates:
        try:
            return json.loads(c)
        except (json.JSONDecodeError, ValueError, RecursionError):
            continue
    return None


def _number(v: object) -> float | None:
    if isinstance(v, bool):
        return None
    if isinstance(v, (int, float)):
        f = float(v)
    elif isinstance(v, str):
        try:
            f = float(v.strip().split()[0]) if v.strip() else math.nan
        except ValueError:
            return None
    else:
        return None
    return f if math.isfinite(f) else None


def _horizon_of(key: object) -> float | None:
    m = _KEY_NUMBER.match(str(key))
    return float(m.group(1)) if m else None


def _poses_from(obj: object) -> tuple[list[object] | None, ParseResult | None]:
    """The 6 pose objects in horizon order, or a failure."""
    if isinstance(obj, list):
        if len(obj) != len(FUTURE_TIMES_S):
            return None, ParseResult(False, reason=FailureReason.WRONG_COUNT, detail=f"list of {len(obj)} poses")
        return list(obj), None
    if not isinstance(obj, dict):
        return None, ParseResult(False, reason=FailureReason.BAD_JSON, detail=f"top level is {type(obj).__name__}")
    by_h: dict[float, object] = {}
    unknown = []
    for k, v in obj.items():
        h = _horizon_of(k)
        if h is None:
            unknown.append(k)
        else:
            by_h[round(h, 3)] = v
    if not by_h and len(obj) == 1:  # one wrapper level, e.g. {"trajectory": {...}}
        return _poses_from(next(iter(obj.values())))
    missing = [h for h in FUTURE_TIMES_S if round(h, 3) not in by_h]
    extra = sorted(set(by_h) - {round(h, 3) for h in FUTURE_TIMES_S})
    if extra:
        return None, ParseResult(False, reason=FailureReason.WRONG_COUNT, detail=f"unexpected horizons {extra}")
    if missing:
        return None, ParseResult(False, reason=FailureReason.MISSING_KEY, detail=f"missing horizons {missing}")
    return [by_h[round(h, 3)] for h in FUTURE_TIMES_S], None


def parse_trajectory(text: str | None, bounds: ValueBounds | None = None) -> ParseResult:
    """Read a contract trajectory out of model text; never raises.

    Tolerates code fences, text around the object, trailing commas, single quotes, numbers written as
    strings, keys like "0.5s", and one wrapper object. Speeds come back in m/s.

    Args:
        text: the generated text.
        bounds: the plausible range of x / y (m) and velocity (km/h); a value outside it is an
            ``OUT_OF_RANGE`` failure. None: the default ``ValueBounds()``.
    """
    try:
        return _parse(text, bounds if bounds is not None else ValueBounds())
    except Exception as e:  # noqa: BLE001 -- the contract: parsing never crashes
        return ParseResult(False, reason=FailureReason.BAD_JSON, detail=f"unexpected {type(e).__name__}")


def _out_of_range(vals: np.ndarray, bounds: ValueBounds) -> str | None:
    """A note naming the first value of vals (6, 3: x, y, km/h) outside bounds, or None."""
    lim_xy, lim_v = bounds.max_abs_position_m, bounds.max_velocity_kmh
    for i in range(vals.shape[0]):
        for j, f in enumerate(POSE_FIELDS):
            v = vals[i, j]
            bad = (abs(v) > lim_xy) if f != "velocity" else not (0.0 <= v <= lim_v)
            if bad:
                rng = f"|{f}| <= {lim_xy:g} m" if f != "velocity" else f"0 <= velocity <= {lim_v:g} km/h"
                return f"{HORIZON_KEYS[i]}.{f} = {v:g} outside {rng}"
    return None


def _parse(text: str | None, bounds: ValueBounds) -> ParseResult:
    if text is None or not str(text).strip():
        return ParseResult(False, reason=FailureReason.EMPTY)
    text = str(text)
    fenced = _FENCE.search(text)
    body = fenced.group(1) if fenced and "{" in fenced.group(1) else text
    obj_text, why = _extract_object(body)
    if obj_text is None:
        return ParseResult(False, reason=why)
    obj = _loads_tolerant(obj_text)
    if obj is None:
        return ParseResult(False, reason=FailureReason.BAD_JSON, detail=obj_text[:80])
    poses, fail = _poses_from(obj)
    if fail is not None:
        return fail
    vals = np.zeros((len(FUTURE_TIMES_S), 3))
    for i, pose in enumerate(poses):
        if not isinstance(pose, dict):
            return ParseResult(False, reason=FailureReason.BAD_JSON, detail=f"pose {HORIZON_KEYS[i]} is not an object")
        lower = {str(k).strip().lower(): v for k, v in pose.items()}
        for j, f in enumerate(POSE_FIELDS):
            if f not in lower:
                return ParseResult(False, reason=FailureReason.MISSING_KEY, detail=f"{HORIZON_KEYS[i]} has no {f!r}")
            num = _number(lower[f])
            if num is None:
                return ParseResult(
                    False, reason=FailureReason.BAD_NUMBER, detail=f"{HORIZON_KEYS[i]}.{f} = {lower[f]!r}"
                )
            vals[i, j] = num
    too_far = _out_of_range(vals, bounds)
    if too_far is not None:
        return ParseResult(False, reason=FailureReason.OUT_OF_RANGE, detail=too_far)
    return ParseResult(True, x=vals[:, 0].copy(), y=vals[:, 1].copy(), speed_mps=vals[:, 2] / KMH_PER_MPS)

"""Other planners' output files, read as they are, into ``{sample_token: entry}`` for ``kept score``.

Researchers score the planners they compare against from those planners' own files. Besides our
``{sample_token: [[x, y] x 6]}`` JSON (``kept export-predictions``) this reads:

- ``kept_authors``: the KEPT authors' evaluation records (``eval/add_valid_res_in_json.py``): a JSON list of
  objects with ``sample_token`` and ``predict_traj``, the model's answer ``{"0.5 seconds": {"x", "y", ...},
  ... "3.0 seconds": ...}`` (a dict, or that dict as a JSON string), time keys read as the authors' parser
  does (the number in the key, the nearest of 0.5 ... 3.0 s). Records whose generation failed are absent
  from such a file (the authors drop them): those tokens are "not predicted".
- ``fsdrive``: FSDrive-style ``{sample_token: "[(x, y), (x, y), ...]"}``: a string of six pairs, read by a
  number pattern, never evaluated as Python.
- ``pickle``: ``{sample_token: ndarray (6, 2)}`` pickles (Agent-Driver's ``pred_trajs_dict.pkl``,
  OpenDriveVLA's outputs), through ``restricted_load``: an unpickler that admits numpy arrays, numpy
  scalars and plain builtin containers and numbers, and refuses every other class or function, so a
  hostile pickle cannot run code.

Each reader returns the entries as found; ``export.check_entry`` judges each one (a bad entry is a failure
with a reason, never a crash).
"""

from __future__ import annotations

import io
import json
import pickle
import re
from pathlib import Path
from typing import Any

import numpy as np

from kept_lib.dataset.constants import FUTURE_TIMES_S
from kept_lib.engine.stage_api import StageInputError

#: What a pickle may build (module -> names). numpy's array and scalar reconstruction (numpy 1 and 2
#: module paths), dtypes, and builtin containers and numbers; ``_codecs.encode`` rebuilds the bytes of
#: arrays pickled with protocol 2. Nothing here calls arbitrary code.
PICKLE_ALLOWED = {
    "numpy": {"ndarray", "dtype"},
    "numpy.core.multiarray": {"_reconstruct", "scalar"},
    "numpy._core.multiarray": {"_reconstruct", "scalar"},
    "numpy.core.numeric": {"_frombuffer"},
    "numpy._core.numeric": {"_frombuffer"},
    "builtins": {"dict", "list", "tuple", "set", "frozenset", "int", "float", "complex", "str", "bytes",
                 "bytearray", "bool"},
    "_codecs": {"encode"},
    "collections": {"OrderedDict"},
}

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_PAIR = re.compile(rf"\(\s*({_NUMBER})\s*,\s*({_NUMBER})\s*\)")
_PAIRS_ONLY = re.compile(rf"^\s*\[\s*(?:\(\s*{_NUMBER}\s*,\s*{_NUMBER}\s*\)\s*,?\s*)*\]\s*$")


class RefusedPickle(pickle.UnpicklingError):
    """The pickle names a class or function outside ``PICKLE_ALLOWED``."""


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if name in PICKLE_ALLOWED.get(module, ()):
            return super().find_class(module, name)
        raise RefusedPickle(f"refused {module}.{name}: a predictions pickle may hold only numpy arrays "
                            "and builtin containers and numbers")


def restricted_load(data: bytes) -> Any:
    """Unpickle ``data`` admitting only ``PICKLE_ALLOWED``.

    Raises:
        RefusedPickle: the pickle names anything else (a class, ``os.system``, ``eval`` ...).
    """
    return _RestrictedUnpickler(io.BytesIO(data)).load()


def read_pickle_predictions(path: Path, raw: bytes) -> dict[str, Any]:
    """``{sample_token: ndarray (6, 2)}`` from a pickle, through ``restricted_load``.

    Raises:
        StageInputError: refused, corrupt, or not a mapping of sample tokens.
    """
    try:
        obj = restricted_load(raw)
    except RefusedPickle as e:
        raise StageInputError(f"{path}: {e}") from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, ImportError, IndexError,
            KeyError, MemoryError, RecursionError, OverflowError) as e:
        raise StageInputError(f"{path}: not a readable predictions pickle ({type(e).__name__}: "
                              f"{' '.join(str(e).split())[:200]})") from None
    if not isinstance(obj, dict):
        raise StageInputError(f"{path}: expected a pickled dict {{sample_token: array (6, 2)}}, got {type(obj).__name__}")
    return {str(k): (v.tolist() if isinstance(v, np.ndarray) and v.dtype != object else v) for k, v in obj.items()}


def fsdrive_pairs(text: str) -> list[list[float]] | str:
    """``"[(1.0, 2.0), (3.5, -1)]"`` -> ``[[1.0, 2.0], [3.5, -1.0]]``; a string of any other shape is returned
    unchanged (``check_entry`` then counts it ``bad_type``)."""
    if len(text) > 10_000 or not _PAIRS_ONLY.match(text):
        return text
    return [[float(x), float(y)] for x, y in _PAIR.findall(text)]


def _step_of(key: str) -> int | None:
    """The step index of a time key (``"0.5 seconds"``, ``"1s"``, ``"t+1.5"``): the nearest of 0.5 ... 3.0 s."""
    found = re.search(_NUMBER, key)
    if found is None:
        return None
    t = float(found.group())
    return min(range(len(FUTURE_TIMES_S)), key=lambda i: abs(FUTURE_TIMES_S[i] - t))


def kept_answer_trajectory(answer: Any) -> Any:
    """A KEPT-contract answer (``{"0.5 seconds": {"x", "y", ...}, ...}``, or that JSON as a string) as six
    ``[x, y]``; anything else is returned unchanged for ``check_entry`` to judge."""
    if isinstance(answer, str):
        try:
            answer = json.loads(answer[:100_000])
        except (json.JSONDecodeError, RecursionError):
            return answer
    if isinstance(answer, list) and len(answer) == 1 and isinstance(answer[0], (str, dict)):
        return kept_answer_trajectory(answer[0])  # the authors' inference writes a one-element list
    if not isinstance(answer, dict):
        return answer
    steps: list[Any] = [None] * len(FUTURE_TIMES_S)
    for key, point in answer.items():
        i = _step_of(str(key))
        if i is None:
            continue
        if isinstance(point, dict) and "x" in point and "y" in point:
            steps[i] = [point["x"], point["y"]]
        elif isinstance(point, (list, tuple)) and len(point) >= 2:
            steps[i] = list(point[:2])
    return steps if all(s is not None for s in steps) else None


def normalise_json_predictions(obj: Any, path: Path) -> tuple[dict[str, Any], str]:
    """A parsed JSON file in any of the module's shapes -> (``{sample_token: entry}``, its format name).

    Raises:
        StageInputError: a shape none of the readers knows.
    """
    if isinstance(obj, list):
        records = [r for r in obj if isinstance(r, dict)]
        token_key = next((k for k in ("sample_token", "token") if records and all(k in r for r in records)), None)
        if not records or token_key is None or not any("predict_traj" in r for r in records):
            raise StageInputError(f"{path}: expected a JSON object {{sample_token: [[x, y] x 6]}} or the KEPT authors' "
                                  "list of records with 'sample_token' and 'predict_traj', got a list of something else")
        return ({str(r[token_key]): kept_answer_trajectory(r.get("predict_traj")) for r in records
                 if r.get("predict_traj") is not None}, "kept_authors")
    if not isinstance(obj, dict):
        raise StageInputError(f"{path}: expected a JSON object {{sample_token: [[x, y] x 6]}}, got {type(obj).__name__}")
    if obj and all(isinstance(v, str) for v in obj.values()):
        return {str(k): fsdrive_pairs(v) for k, v in obj.items()}, "fsdrive"
    return obj, "kept"


#: A frame is guessed only from files whose typical 3 s displacement is at least this (a fleet standing
#: still says nothing about which axis is forward), and only when one axis dominates by this factor.
FRAME_GUESS_MIN_M = 1.0
FRAME_GUESS_RATIO = 2.0


def guess_frame(trajectories: np.ndarray) -> tuple[str | None, float, float]:
    """Which frame a file's trajectories look like, from which axis carries the motion.

    Args:
        trajectories: (N, 6, 2) well-formed entries of the file, as given (x, y of each step).

    Returns:
        (``"ego"`` (x forward) | ``"lidar"`` (y forward, x right) | None when it cannot tell, median |x| and
        median |y| of the 3 s point). Cars mostly drive forward, so the axis whose 3 s displacement is
        ``FRAME_GUESS_RATIO`` times the other's is the forward one.
    """
    if trajectories.size == 0:
        return None, 0.0, 0.0
    end = np.abs(trajectories[:, -1, :])
    ax, ay = float(np.median(end[:, 0])), float(np.median(end[:, 1]))
    if max(ax, ay) < FRAME_GUESS_MIN_M:
        return None, ax, ay
    if ay > FRAME_GUESS_RATIO * ax:
        return "lidar", ax, ay
    if ax > FRAME_GUESS_RATIO * ay:
        return "ego", ax, ay
    return None, ax, ay

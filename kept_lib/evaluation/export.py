"""Planner outputs as plain JSON, and scoring of such a file with the protocols and sample set of ``evaluate``.

File format (no pickle; the shape UniAD / VAD / Agent-Driver results are usually passed around in)::

    {"<sample_token>": [[x, y], [x, y], [x, y], [x, y], [x, y], [x, y]], ...}

the 6 waypoints at +0.5 … +3.0 s of the nuScenes keyframe ``sample_token``, in metres, in the ``ego`` or the
``lidar`` frame (``kept_lib.evaluation.planner_frames`` defines both and converts between them).
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from kept_lib.engine.stage_api import ArtifactView, StageInputError
from kept_lib.evaluation.planner_frames import FRAMES, ego_to_lidar, lidar_calibrations, lidar_to_ego

N_STEPS = 6


# ------------------------------------------------------------------------------------------ artifacts


def evaluate_config(evaluate: ArtifactView):
    """The ``EvaluateConfig`` an evaluate artifact was computed with (from its manifest)."""
    from kept_lib.evaluation.config import EvaluateConfig

    cfg = evaluate.config
    section = cfg.get("evaluate", cfg) if isinstance(cfg, dict) else {}
    try:
        return EvaluateConfig.model_validate(section)
    except ValueError as e:
        raise StageInputError(f"evaluate/{evaluate.key}: manifest config is not an evaluate config ({e})") from None


def _parent(parents: Mapping[str, ArtifactView], name: str, evaluate: ArtifactView) -> ArtifactView:
    if name not in parents:
        raise StageInputError(f"evaluate/{evaluate.key} has no {name!r} parent in the store (parents: {sorted(parents)})")
    return parents[name]


def _tokens(clips: ArtifactView, subset: str) -> dict[str, str]:
    df = clips.read_parquet(f"{subset}.parquet", ("clip_id", "sample_token"))
    return dict(zip(df["clip_id"].astype(str), df["sample_token"].astype(str)))


def _calibrations(parents: Mapping[str, ArtifactView], tokens: Sequence[str]):
    from kept_lib.dataset import get_dataroot

    if "dataset" not in parents:
        raise StageInputError("the LiDAR frame needs the dataset artifact (its LIDAR_TOP calibration)")
    dataroot, version = get_dataroot(parents["dataset"])
    return lidar_calibrations(dataroot, version, tokens)


def export_predictions(
    evaluate: ArtifactView, parents: Mapping[str, ArtifactView], method: str | None = None, frame: str = "ego"
) -> tuple[dict[str, list[list[float]]], dict[str, Any]]:
    """One method's predictions of an evaluate artifact's subset as ``{sample_token: [[x, y] x 6]}``.

    Args:
        evaluate: the evaluate artifact (its config names the subset and the KEPT label).
        parents: its parents by stage (``predict``, ``baselines``, ``clips``; ``dataset`` for the LiDAR frame).
        method: the KEPT label (default) or a baseline name.
        frame: ``ego`` or ``lidar``.

    Returns:
        (the JSON object, info: method, frame, n_written, failures omitted by reason). A KEPT failure (the
        ``kept_lib.evaluation.failures`` rules) is left out of the file: a scorer counts it as missing and
        applies its failure policy, as evaluate did.
    """
    from kept_lib.evaluation import data as D
    from kept_lib.evaluation.failures import check_predictions, failure_counts
    from kept_lib.evaluation.predictions import KEPT_PREDICTION_COLUMNS

    if frame not in FRAMES:
        raise StageInputError(f"frame must be one of {FRAMES}, got {frame!r}")
    cfg = evaluate_config(evaluate)
    method = method or cfg.kept_label
    if method == cfg.kept_label:
        view, rel, cols = _parent(parents, "predict", evaluate), "predictions.parquet", KEPT_PREDICTION_COLUMNS
    else:
        view, rel, cols = _parent(parents, "baselines", evaluate), f"predictions/{method}.parquet", D.PREDICTION_COLUMNS
        if not (view.path / rel).is_file():
            raise StageInputError(f"method {method!r}: baselines/{view.key} has no {rel} "
                                  f"(methods: {cfg.kept_label}, {', '.join(sorted(p.stem for p in (view.path / 'predictions').glob('*.parquet')))})")
    pred = D.read_table(view, rel, cols)
    tokens = _tokens(_parent(parents, "clips", evaluate), cfg.subset)
    unknown = [c for c in pred["clip_id"].astype(str) if c not in tokens]
    if unknown:
        raise StageInputError(f"{view.stage}/{view.key}/{rel}: clip {unknown[0]!r} is not in clips subset {cfg.subset!r}")
    rows = pred.to_dict("records")
    arr, reasons = check_predictions(rows, cfg.max_abs_position_m)
    ok = [i for i, r in enumerate(reasons) if r is None]
    toks = [tokens[str(rows[i]["clip_id"])] for i in ok]
    calib = _calibrations(parents, toks) if frame == "lidar" else {}
    out: dict[str, list[list[float]]] = {}
    for i, tok in zip(ok, toks):
        traj = arr[i] if frame == "ego" else ego_to_lidar(arr[i], *calib[tok])
        out[tok] = [[float(x), float(y)] for x, y in traj]
    counts = failure_counts(reasons)
    info = {"method": method, "frame": frame, "subset": cfg.subset, "n_written": len(out),
            "n_omitted": counts["n_failed"], "omitted_by_reason": counts["failures_by_reason"]}
    return out, info


def write_prediction_file(obj: Mapping[str, Any], path: Path) -> Path:
    """Write the JSON atomically (temporary file, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, allow_nan=False)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


#: Largest predictions file ``kept score`` reads. nuScenes val (6,019 samples) is ~1.5 MB as JSON, all of
#: trainval's keyframes ~9 MB; JSON parses to ~16x its size in memory, so this bounds memory at ~1 GB.
MAX_PREDICTION_FILE_BYTES = 64 * 2**20
#: Most samples a Parquet predictions file may hold (all of nuScenes has ~40k keyframes).
MAX_PREDICTION_ROWS = 1_000_000


def read_prediction_file(path: Path) -> dict[str, Any]:
    """``read_planner_predictions`` without the format name."""
    return read_planner_predictions(path)[0]


#: Suffixes read as pickles (through ``planner_files.restricted_load`` only).
PICKLE_SUFFIXES = (".pkl", ".pickle")


def read_planner_predictions(path: Path) -> tuple[dict[str, Any], str]:
    """A ``{sample_token: [[x, y] x 6]}`` JSON file (or Parquet with ``sample_token``, ``pred_x``, ``pred_y``),
    or another planner's file as it is (``kept_lib.evaluation.planner_files``: the KEPT authors' records,
    FSDrive-style strings, ``{token: ndarray (6, 2)}`` pickles through a restricted unpickler).

    Entries are returned as read; ``score_predictions`` checks each (a bad entry is a failure with a reason).
    The file may come from anyone: it is refused above ``MAX_PREDICTION_FILE_BYTES``, JSON nesting past
    Python's recursion limit is an error, and an integer is read as a float (a 5,000-digit integer is then
    a non-finite entry, counted as a failure, not a crash in Python's int parser).

    Returns:
        (``{sample_token: entry}``, the format read: ``kept``, ``parquet``, ``kept_authors``, ``fsdrive``, ``pickle``).

    Raises:
        StageInputError: missing, too large, unreadable, not JSON / Parquet / an admitted pickle, nested too
            deep, not a mapping of sample tokens, or empty.
    """
    from kept_lib.evaluation.planner_files import normalise_json_predictions, read_pickle_predictions

    path = Path(path)
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise StageInputError(f"{path}: no such file") from None
    except OSError as e:
        raise StageInputError(f"{path}: cannot be read ({e.strerror})") from None
    if not path.is_file():
        raise StageInputError(f"{path}: not a regular file")
    if size > MAX_PREDICTION_FILE_BYTES:
        raise StageInputError(f"{path}: {size / 2**20:.0f} MiB is larger than the {MAX_PREDICTION_FILE_BYTES // 2**20} "
                              "MiB a predictions file may be (nuScenes val is ~1.5 MB); is it the right file?")
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        columns = ["sample_token", "pred_x", "pred_y"]
        try:  # the footer first: a kB of run-length-encoded Parquet can hold billions of values
            meta = pq.read_metadata(path)
            values = sum(meta.row_group(i).column(j).num_values
                         for i in range(meta.num_row_groups) for j in range(meta.num_columns))
            missing = [c for c in columns if c not in meta.schema.to_arrow_schema().names]
            if missing:
                raise StageInputError(f"{path}: missing columns {missing}")
            if meta.num_rows > MAX_PREDICTION_ROWS or values > 16 * MAX_PREDICTION_ROWS:
                raise StageInputError(f"{path}: {meta.num_rows:,} rows, {values:,} values: more than a predictions "
                                      f"file may hold ({MAX_PREDICTION_ROWS:,} samples of 6 waypoints)")
            df = pd.read_parquet(path, columns=columns)
        except StageInputError:
            raise
        except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a corrupt file
            raise StageInputError(f"{path}: unreadable parquet ({_short(e)})") from None
        return {str(t): (x, y) for t, x, y in zip(df["sample_token"], df["pred_x"], df["pred_y"])}, "parquet"
    if path.suffix in PICKLE_SUFFIXES:
        try:
            with open(path, "rb") as f:
                raw = f.read(MAX_PREDICTION_FILE_BYTES + 1)
        except OSError as e:
            raise StageInputError(f"{path}: cannot be read ({e.strerror})") from None
        if len(raw) > MAX_PREDICTION_FILE_BYTES:  # grew since the stat
            raise StageInputError(f"{path}: larger than {MAX_PREDICTION_FILE_BYTES // 2**20} MiB")
        obj = read_pickle_predictions(path, raw)
        if not obj:
            raise StageInputError(f"{path}: holds no predictions")
        return obj, "pickle"
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_PREDICTION_FILE_BYTES + 1)
        if len(raw) > MAX_PREDICTION_FILE_BYTES:  # grew since the stat
            raise StageInputError(f"{path}: larger than {MAX_PREDICTION_FILE_BYTES // 2**20} MiB")
        obj = json.loads(raw.decode("utf-8"), parse_int=float)
    except FileNotFoundError:
        raise StageInputError(f"{path}: no such file") from None
    except RecursionError:
        raise StageInputError(f"{path}: the JSON nests too deep to be a predictions file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise StageInputError(f"{path}: not a JSON file ({_short(e)})") from None
    except ValueError as e:  # what json raises beyond JSONDecodeError (numbers it cannot hold)
        raise StageInputError(f"{path}: not a predictions JSON file ({_short(e)})") from None
    obj, fmt = normalise_json_predictions(obj, path)
    if not obj:
        raise StageInputError(f"{path}: holds no predictions")
    return obj, fmt


def _short(error: Exception, limit: int = 300) -> str:
    text = " ".join(str(error).split())
    return text if len(text) <= limit else f"{text[:limit]}..."


def check_entry(entry: Any, max_abs_position_m: float) -> tuple[np.ndarray | None, str | None]:
    """One file entry as a (6, 2) trajectory, or why not: [[x, y] x 6] (JSON) or (pred_x, pred_y) (Parquet)."""
    from kept_lib.evaluation.failures import check_trajectory

    if isinstance(entry, tuple):
        return check_trajectory(entry[0], entry[1], max_abs_position_m)
    if entry is None:
        return None, "missing"
    try:
        a = np.asarray(entry, dtype=np.float64)
    except (TypeError, ValueError, OverflowError, RecursionError):  # strings, objects, ragged pairs, huge ints, deep lists
        return None, "bad_type"
    if a.shape != (N_STEPS, 2):
        return None, "wrong_length"
    return check_trajectory(a[:, 0], a[:, 1], max_abs_position_m)


def score_predictions(
    evaluate: ArtifactView,
    parents: Mapping[str, ArtifactView],
    predictions: Mapping[str, Any],
    *,
    frame: str = "ego",
    label: str = "file",
    where: str = "predictions",
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Score a ``{sample_token: [[x, y] x 6]}`` mapping like ``evaluate`` scored its artifact.

    Same protocols, occupancy override, exact-collision switch, failure policy and sample set (the
    evaluate artifact's ``sample_set.json`` clip ids) as the evaluate artifact. Tokens outside the sample
    set are ignored (counted); a sample-set token without an entry is a failure (``not_predicted``), as is
    a wrong-length, non-finite, out-of-range or malformed entry.

    Returns:
        (table: one row per protocol, the evaluate table's columns; info: counts, failures, ignored tokens).

    Raises:
        StageInputError: a bad frame, or no token of the file is in the sample set.
    """
    from kept_lib.evaluation import data as D
    from kept_lib.evaluation.config import get_protocol
    from kept_lib.evaluation.failures import apply_failure_policy, failure_counts
    from kept_lib.evaluation.scoring import score_methods
    from kept_lib.evaluation.tables import add_failure_columns

    if frame not in FRAMES:
        raise StageInputError(f"frame must be one of {FRAMES}, got {frame!r}")
    cfg = evaluate_config(evaluate)
    sample_set = evaluate.read_json("sample_set.json")
    ids = [str(c) for c in sample_set["clip_ids"]]
    clips_view = _parent(parents, "clips", evaluate)
    clips = D.load_clips(clips_view, cfg.subset).set_index("clip_id", drop=False).loc[ids].reset_index(drop=True)
    tokens = _tokens(clips_view, cfg.subset)
    toks = [tokens[c] for c in ids]
    in_set = set(toks)
    hits = [t for t in predictions if t in in_set]
    if not hits:
        raise StageInputError(f"{where}: none of its {len(predictions)} sample tokens is in the sample set of "
                              f"evaluate/{evaluate.key} ({len(ids)} clips of subset {cfg.subset!r})")
    arr = np.full((len(toks), N_STEPS, 2), np.nan)
    reasons: list[str | None] = []
    for i, tok in enumerate(toks):
        traj, why = check_entry(predictions[tok], np.inf) if tok in predictions else (None, "not_predicted")
        if traj is not None:
            arr[i] = traj
        reasons.append(why)  # the range is checked in the ego frame below
    given_lidar = arr.copy()  # the file's own points (the LiDAR frame's are what the named protocols score)
    if frame == "lidar":
        good = [i for i, r in enumerate(reasons) if r is None]
        calib = _calibrations(parents, [toks[i] for i in good])
        for i in good:
            arr[i] = lidar_to_ego(arr[i], *calib[toks[i]])
    for i, r in enumerate(reasons):
        if r is None and np.abs(arr[i]).max() > cfg.max_abs_position_m:
            arr[i], reasons[i] = np.nan, "out_of_range"
    failed = np.array([r is not None for r in reasons], bool)
    gt, valid = D.gt_arrays(clips, f"clips/{clips_view.key}/{cfg.subset}.parquet")
    pred, keep = apply_failure_policy(cfg.failure_policy, arr, failed, clips)
    if not keep.any():
        raise StageInputError(f"{where}: every prediction failed; nothing to score under failure_policy='exclude'")
    scored_ids = [c for c, k in zip(ids, keep) if k]
    agents = D.load_agents(clips_view, scored_ids)
    protocols = [get_protocol(p) for p in cfg.protocols]
    lidar = D.load_lidar_frames(clips_view, cfg.subset, scored_ids, valid[keep]) if any(
        p.trajectory_point != "rear_axle" for p in protocols) else None
    lidar_preds = None
    if frame == "lidar" and lidar is not None:
        # A LiDAR-frame file is scored on its own points (not round-tripped through lidar_to_ego, which has no
        # exact inverse for a plan whose chords no rear-axle path makes); failures as the policy replaced them.
        converted = {label: pred[keep]}
        from kept_lib.evaluation.scoring import lidar_points

        lp = lidar_points(converted, lidar[0], lidar[1])[label]
        own = ~failed[keep]
        lp[own] = given_lidar[keep][own]
        lidar_preds = {label: lp}
    scores = score_methods({label: pred[keep]}, gt[keep], valid[keep], agents, protocols,
                           cfg.include_pedestrians, cfg.exact_collision, lidar=lidar, lidar_preds=lidar_preds)
    table = pd.DataFrame(scores["rows"])
    table.insert(3, "ego_status", None)
    counts = failure_counts(reasons)
    add_failure_columns(table, label, counts, cfg.failure_policy)
    info = {"evaluate": f"evaluate/{evaluate.key}", "frame": frame, "subset": cfg.subset, "n_sample_set": len(ids),
            "n_evaluated": len(scored_ids), "n_ignored_tokens": len(predictions) - len(hits), **counts,
            "failure_policy": cfg.failure_policy,
            "failures": [{"sample_token": t, "clip_id": c, "reason": r} for t, c, r in zip(toks, ids, reasons) if r]}
    return table, info


def evaluate_parents(store, evaluate: ArtifactView) -> dict[str, ArtifactView]:
    """The parent artifacts of an evaluate artifact, by stage, read from its manifest."""
    out = {}
    for stage, key in (evaluate.manifest.get("parents") or {}).items():
        name = stage.split("#")[0]
        out[name] = store.view(name, key)
    return out

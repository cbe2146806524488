"""`kept score` reads other planners' files as they are and does not assume a frame silently (issue 37
point 5): the KEPT authors' records, FSDrive-style strings, {token: array} pickles through a restricted
unpickler; a file that looks like the other frame is refused unless --frame is given; --strict."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from _demo_artifacts import build_demo_artifacts

from kept_lib.engine.stage_api import ArtifactView, StageContext, StageInputError
from kept_lib.evaluation.config import BaselinesConfig, EgoMLPConfig, EvaluateConfig
from kept_lib.evaluation.export import check_entry, export_predictions, read_planner_predictions, write_prediction_file
from kept_lib.evaluation.planner_files import fsdrive_pairs, guess_frame, kept_answer_trajectory, restricted_load
from kept_lib.evaluation.stage import run_baselines_stage, run_evaluate_stage

RNG = np.random.RandomState(0)


def _forward_trajectories(n: int) -> np.ndarray:
    """(n, 6, 2) ego-frame plans of cars driving forward at 2-15 m/s with gentle curvature."""
    speed = RNG.uniform(2, 15, size=(n, 1))
    t = np.arange(1, 7) * 0.5
    x = speed * t
    y = RNG.uniform(-0.03, 0.03, size=(n, 1)) * x ** 2
    return np.stack([x, y], axis=-1)


def _to_lidar_axes(ego: np.ndarray) -> np.ndarray:
    """The same plans with the LiDAR frame's axes (x right = -y left, y forward = x forward)."""
    return np.stack([-ego[..., 1], ego[..., 0]], axis=-1)


# ------------------------------------------------------------------------------------------ frame guess


def test_the_frame_is_guessed_from_which_axis_carries_the_motion():
    ego = _forward_trajectories(50)
    assert guess_frame(ego)[0] == "ego"
    assert guess_frame(_to_lidar_axes(ego))[0] == "lidar"
    assert guess_frame(ego * 0.01)[0] is None  # standing still: cannot tell
    assert guess_frame(np.zeros((0, 6, 2)))[0] is None
    diagonal = np.repeat(ego[..., :1], 2, axis=-1)  # as much sideways as forward: cannot tell
    assert guess_frame(diagonal)[0] is None


# ------------------------------------------------------------------------------------------ other planners' files


def test_fsdrive_strings_are_read_by_pattern_never_evaluated():
    assert fsdrive_pairs("[(1.0, 2.5), (3, -4e-1)]") == [[1.0, 2.5], [3.0, -0.4]]
    for hostile in ("__import__('os').system('true')", "[(1, 2), (3, 4)] + x", "[(1, 2)" * 5000):
        assert fsdrive_pairs(hostile) == hostile  # left as it is: check_entry counts it bad_type
        assert check_entry(fsdrive_pairs(hostile), 1e4) == (None, "bad_type")


def test_kept_authors_answers_become_six_points_in_time_order():
    answer = {f"{t:.1f} seconds": {"x": 2.0 * t, "y": -t, "velocity": 10.0} for t in (3.0, 0.5, 1.5, 1.0, 2.5, 2.0)}
    expected = [[2.0 * t, -t] for t in (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)]
    assert kept_answer_trajectory(answer) == expected
    assert kept_answer_trajectory(json.dumps(answer)) == expected  # the answer as the model's JSON text
    assert kept_answer_trajectory([json.dumps(answer)]) == expected  # the inference's one-element list
    assert kept_answer_trajectory({k: v for k, v in list(answer.items())[:5]}) is None  # a step missing


def test_each_format_is_read_with_its_name(tmp_path):
    plans = {f"tok{i}": p for i, p in enumerate(_forward_trajectories(4).round(3).tolist())}
    files = {
        "ours.json": (json.dumps(plans), "kept"),
        "fsdrive.json": (json.dumps({t: "[" + ", ".join(f"({x}, {y})" for x, y in p) + "]" for t, p in plans.items()}), "fsdrive"),
        "authors.json": (json.dumps([{"sample_token": t, "predict_traj": {f"{0.5 * (i + 1)} seconds": {"x": x, "y": y}
                                                                           for i, (x, y) in enumerate(p)}}
                                     for t, p in plans.items()] + [{"sample_token": "failed", "predict_traj": None}]),
                         "kept_authors"),
    }
    for name, (text, fmt) in files.items():
        (tmp_path / name).write_text(text)
        got, got_fmt = read_planner_predictions(tmp_path / name)
        assert got_fmt == fmt and {t: check_entry(e, 1e4)[0].tolist() for t, e in got.items()} == plans, name
    for protocol in (2, 4, 5):  # Agent-Driver's pred_trajs_dict.pkl shape, every protocol numpy writes
        path = tmp_path / f"agent_driver_{protocol}.pkl"
        path.write_bytes(pickle.dumps({t: np.asarray(p, dtype=np.float64) for t, p in plans.items()}, protocol=protocol))
        got, fmt = read_planner_predictions(path)
        assert fmt == "pickle" and {t: check_entry(e, 1e4)[0].tolist() for t, e in got.items()} == plans


class _Boom:
    def __reduce__(self):
        return (os.system, ("touch pwned-by-pickle",))


class _Custom:
    pass


@pytest.mark.parametrize("payload", [_Boom(), {"tok": _Custom()}, {"tok": eval}, {"tok": np.random.RandomState(0)}],
                         ids=["os.system", "a class", "builtins.eval", "numpy RandomState"])
def test_a_pickle_with_anything_but_arrays_and_builtins_is_refused_and_runs_nothing(tmp_path, monkeypatch, payload):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "hostile.pkl"
    path.write_bytes(pickle.dumps(payload))
    with pytest.raises(StageInputError, match="refused"):
        read_planner_predictions(path)
    with pytest.raises(pickle.UnpicklingError):
        restricted_load(path.read_bytes())
    assert not (tmp_path / "pwned-by-pickle").exists()


def test_a_corrupt_or_wrong_shaped_pickle_is_one_error(tmp_path):
    for name, data, match in [("cut.pkl", pickle.dumps({"t": np.zeros((6, 2))})[:-9], "not a readable"),
                              ("list.pkl", pickle.dumps([1, 2]), "expected a pickled dict")]:
        (tmp_path / name).write_bytes(data)
        with pytest.raises(StageInputError, match=match):
            read_planner_predictions(tmp_path / name)


# ------------------------------------------------------------------------------------------ kept score


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    """A demo evaluate artifact (as test_stage builds it) and its parents."""
    root = tmp_path_factory.mktemp("score")
    views = build_demo_artifacts(root, n_test=5, n_finetune=20)
    out = root / "baselines" / "k"
    out.mkdir(parents=True)
    s = run_baselines_stage(StageContext("baselines", BaselinesConfig(mlp=EgoMLPConfig(epochs=5, hidden_dim=8)),
                                         {"clips": views["clips"], "retrieve": views["retrieve"]}, out, show_progress=False))
    views["baselines"] = ArtifactView("baselines", "k", out, {"summary": s})
    cfg = dict(n_report_clips=0, object_level_ratio=False)
    ev = root / "evaluate"
    ev.mkdir()
    run_evaluate_stage(StageContext("evaluate", EvaluateConfig(**cfg), dict(views), ev, show_progress=False))
    evaluate = ArtifactView("evaluate", "e", ev, {"config": {"evaluate": EvaluateConfig(**cfg).model_dump()}})
    return evaluate, views


@pytest.fixture
def score_cli(scored, monkeypatch, capfd, tmp_path):
    monkeypatch.syspath_prepend(str(Path(__file__).parents[2] / "flows"))  # the CLI helpers of tests/flows
    from _inprocess import isolate_env, kept_main

    import flows.commands.results

    isolate_env(monkeypatch, tmp_path / "store", tmp_path / "prefect-home")
    monkeypatch.setattr(flows.commands.results, "_evaluate_artifact", lambda args, target: scored)

    def run(*args):
        return kept_main(capfd, "score", *args)

    return run


def _export(scored, tmp_path: Path, frame: str, method: str = "constant_velocity_current_speed") -> Path:
    evaluate, parents = scored
    obj, _ = export_predictions(evaluate, parents, method, frame)
    return write_prediction_file(obj, tmp_path / f"{method}_{frame}.json")


def test_a_lidar_file_scored_without_frame_is_refused_naming_the_fix(scored, score_cli, tmp_path):
    path = _export(scored, tmp_path, "lidar")
    rc, out, err = score_cli(str(path))
    assert rc == 2 and out == "" and "Traceback" not in err
    assert err.startswith(f"kept: {path} looks like the LiDAR frame (x right, y forward)") and "--frame lidar" in err
    rc, out, err = score_cli(str(path), "--frame", "lidar")
    assert rc == 0, err
    assert "lidar frame" in out and "cell boundary" in out  # why its collision can differ from evaluate's


def test_an_explicit_frame_is_obeyed_with_a_warning(scored, score_cli, tmp_path):
    path = _export(scored, tmp_path, "lidar")
    rc, out, err = score_cli(str(path), "--frame", "ego")
    assert rc == 0 and "warning" in err and "looks like the LiDAR frame" in err and "scored as --frame ego" in err


def test_an_ego_file_scores_by_default_and_strict_fails_on_a_missing_token(scored, score_cli, tmp_path):
    path = _export(scored, tmp_path, "ego")
    rc, out, err = score_cli(str(path))
    assert rc == 0 and "ego frame" in out and "cell boundary" not in out, err
    obj = json.loads(path.read_text())
    dropped = sorted(obj)[0]
    del obj[dropped]
    partial = write_prediction_file(obj, tmp_path / "partial.json")
    assert score_cli(str(partial))[0] == 0  # scored, the missing token as a failure
    rc, out, err = score_cli(str(partial), "--strict")
    assert rc == 2 and out == "" and f"--strict: 1 of the" in err and dropped in err


def test_an_agent_driver_pickle_scores_like_the_same_json(scored, score_cli, tmp_path):
    path = _export(scored, tmp_path, "lidar")
    obj = json.loads(path.read_text())
    pkl = tmp_path / "pred_trajs_dict.pkl"
    pkl.write_bytes(pickle.dumps({t: np.asarray(v) for t, v in obj.items()}))
    rc_j, out_j, _ = score_cli(str(path), "--frame", "lidar", "--label", "AD")
    rc_p, out_p, _ = score_cli(str(pkl), "--frame", "lidar", "--label", "AD")
    table = lambda out: [line for line in out.splitlines() if line.startswith("|")]  # noqa: E731
    assert rc_j == rc_p == 0 and table(out_j) == table(out_p) and "a {token: array} pickle" in out_p
    assert pd.notna(len(table(out_p)))

"""bench/what_the_answers_follow.py reads a predict artifact and says what its answers follow: a planner that
writes the truth follows the truth, one that writes its references' futures follows them, and a planner that
only knows each scene's level correlates over the clips but not within scenes."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

SCRIPT = Path(__file__).resolve().parents[3] / "bench" / "what_the_answers_follow.py"
STEPS = np.arange(1, 7) * 0.5


def _load():
    spec = importlib.util.spec_from_file_location("what_the_answers_follow", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _store(tmp_path: Path, answer) -> Path:
    """A store with one clips artifact (12 test clips in 3 scenes, 5 kb clips) and one predict artifact whose
    answer for a clip is ``answer(test_row, its references' x at 3 s)`` (x at each step, y 0)."""
    rng = np.random.default_rng(0)
    scene = np.repeat(["scene-a", "scene-b", "scene-c"], 4)
    speed = np.repeat([4.0, 8.0, 12.0], 4) + rng.normal(0, 1.0, 12)  # most of the spread between scenes
    valid = np.ones((12, 6), bool)
    valid[11, 5] = False  # a clip whose 3 s step lies past its scene's end
    test = pd.DataFrame({"clip_id": [f"{s}/{i}" for i, s in enumerate(scene)], "scene_name": scene, "speed_mps": speed,
                         "fut_x": list(speed[:, None] * STEPS * rng.uniform(0.8, 1.2, (12, 1))),
                         "fut_y": list(np.zeros((12, 6))), "fut_valid": list(valid)})
    kb = pd.DataFrame({"clip_id": [f"kb/{i}" for i in range(5)], "fut_x": list(rng.uniform(5, 40, (5, 1)) * STEPS / 3)})
    clips = tmp_path / "store" / "clips" / "c"
    clips.mkdir(parents=True)
    test.to_parquet(clips / "test.parquet")
    kb.to_parquet(clips / "kb.parquet")
    (clips / "manifest.json").write_text(json.dumps({"stage": "clips", "key": "c"}))
    refs = [[f"kb/{i % 5}", f"kb/{(i * 3 + 1) % 5}"] for i in range(12)]
    rows = []
    for (_, row), ids in zip(test.iterrows(), refs):
        refs_3s = float(np.mean([kb.set_index("clip_id").fut_x[e][-1] for e in ids]))
        x = np.asarray(answer(row, refs_3s), float)
        rows.append({"clip_id": row.clip_id, "parsed": True, "fallback_used": False, "pred_x": list(x),
                     "pred_y": [0.0] * 6, "exemplar_ids": ids})
    predict = tmp_path / "store" / "predict" / "p"
    predict.mkdir(parents=True)
    pd.DataFrame(rows).to_parquet(predict / "predictions.parquet")
    (predict / "manifest.json").write_text(json.dumps({"key": "p" * 32, "parents": {"clips": "c", "stage_c": "m"},
                                                       "summary": {"subset": "test"}, "config": {"predict": {"top_k": 2}}}))
    return predict


def test_a_planner_that_writes_the_truth_follows_the_truth_and_scores_zero(tmp_path):
    f = _load().follow(_store(tmp_path, lambda row, refs: row.fut_x))
    assert np.allclose(f["l2"], 0) and f["n_at_3s"] == 11 and f["n_scenes"] == 3  # the invalid 3 s step left out
    assert f["truth"]["corr"] == pytest.approx(1) and f["truth"]["slope"] == pytest.approx(1)
    assert f["truth"]["corr_within"] == pytest.approx(1) and f["truth"]["mean_abs_diff"] == pytest.approx(0, abs=1e-9)


def test_a_planner_that_copies_its_references_follows_them_not_the_speed(tmp_path):
    f = _load().follow(_store(tmp_path, lambda row, refs: refs * STEPS / 3))
    assert f["references"]["slope"] == pytest.approx(1) and f["references"]["mean_abs_diff"] == pytest.approx(0, abs=1e-9)
    assert f["references"]["slope_within"] == pytest.approx(1)
    assert f["references"]["corr"] > f["speed"]["corr"]


def test_a_planner_that_knows_only_each_scenes_level_does_not_follow_within_scenes(tmp_path):
    level = {"scene-a": 12.0, "scene-b": 24.0, "scene-c": 36.0}  # 4, 8, 12 m/s x 3 s
    f = _load().follow(_store(tmp_path, lambda row, refs: level[row.scene_name] * STEPS / 3))
    assert f["speed"]["corr"] > 0.9  # over the clips, a few scenes' levels look like reading the speed
    assert np.isnan(f["speed"]["corr_within"])  # within a scene the answer never moves
    assert _load().follow(_store(tmp_path / "k0", lambda row, refs: row.fut_x))["references"] is not None

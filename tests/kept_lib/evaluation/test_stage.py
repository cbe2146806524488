"""The evaluate stage end to end on the tiny demo artifacts, and build_ablation_table."""

import json

import numpy as np
import pandas as pd
import pytest

from _demo_artifacts import build_demo_artifacts
from kept_lib.evaluation.baselines import run_baselines_stage
from kept_lib.evaluation.config import BaselinesConfig, EgoMLPConfig, EvaluateConfig
from kept_lib.evaluation.stage import build_ablation_table, kept_uses_ego_status, run_evaluate_stage
from kept_lib.stage_api import ArtifactView, StageContext, StageInputError


@pytest.fixture(scope="module")
def parents(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    views = build_demo_artifacts(root, n_test=5, n_finetune=20)
    out = root / "baselines" / "k"
    out.mkdir(parents=True)
    cfg = BaselinesConfig(mlp=EgoMLPConfig(epochs=10, hidden_dim=16))
    s = run_baselines_stage(StageContext("baselines", cfg, {"clips": views["clips"], "retrieve": views["retrieve"]},
                                         out, show_progress=False))
    views["baselines"] = ArtifactView("baselines", "k", out, {"summary": s})
    return views


def _run(tmp_path, parents, **cfg):
    out = tmp_path / "evaluate"
    out.mkdir()
    ctx = StageContext("evaluate", EvaluateConfig(**cfg), dict(parents), out, show_progress=False)
    return run_evaluate_stage(ctx), out


@pytest.mark.slow
def test_evaluate_stage(tmp_path, parents):
    summary, out = _run(tmp_path, parents, n_report_clips=2)
    json.dumps(summary, allow_nan=False)  # strict JSON
    table = pd.read_parquet(out / "table.parquet")
    assert set(table.protocol) == {"uniad_noavg", "stp3_temavg"}
    assert table.groupby("protocol").size().tolist() == [8, 8]  # KEPT + 7 baselines
    kept = table[(table.method == "KEPT") & (table.protocol == "uniad_noavg")].iloc[0]
    assert kept.n_failed == 1 and kept.ego_status == False  # noqa: E712  (from the predict config)
    assert table.set_index(["protocol", "method"]).loc[("uniad_noavg", "ego_mlp"), "ego_status"] == True  # noqa: E712
    # stay-still L2 at 3 s = mean GT distance at step 6 (hand check from the clips file)
    clips = pd.read_parquet(parents["clips"].path / "test.parquet")
    d6 = np.hypot(np.stack(clips.fut_x)[:, 5], np.stack(clips.fut_y)[:, 5]).mean()
    ss = table[(table.method == "stay_still") & (table.protocol == "uniad_noavg")].iloc[0]
    assert ss.L2_3s == pytest.approx(d6)
    # KEPT's failed clip is scored as stay-still: its step errors equal the stay-still baseline's
    per_sample = pd.read_parquet(out / "per_sample.parquet")
    failed = json.loads((out / "sample_set.json").read_text())["failures"]
    assert failed == [{"clip_id": clips.clip_id[1], "reason": "json_decode"}]
    a = per_sample[(per_sample.clip_id == clips.clip_id[1]) & (per_sample.method == "KEPT")].l2.to_numpy()
    b = per_sample[(per_sample.clip_id == clips.clip_id[1]) & (per_sample.method == "stay_still")].l2.to_numpy()
    np.testing.assert_allclose(a, b)
    assert summary["kept_uniad_noavg_L2_avg"] == pytest.approx(kept.L2_avg)
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 2 + 2 * 2  # horizon charts + (camera, BEV) per clip
    assert "src=\"http" not in html and (out / "report.md").is_file() and (out / "table.md").is_file()
    assert (out / "object_level.parquet").is_file()


def test_exclude_policy_reports_the_failure(tmp_path, parents):
    summary, out = _run(tmp_path, parents, failure_policy="exclude", n_report_clips=0, exact_collision=False,
                        object_level_ratio=False, protocols=["vad_temavg"])
    ss = json.loads((out / "sample_set.json").read_text())
    assert ss["n_evaluated"] == 4 and ss["n_excluded"] == 1 and ss["n_failed"] == 1
    assert summary["metrics"]["vad_temavg"]["stay_still"]["n_samples"] == 4  # same set for every method


def test_stray_predictions_raise(tmp_path, parents):
    with pytest.raises(StageInputError, match="not in clips subset 'finetune'"):
        _run(tmp_path, parents, subset="finetune")


def test_kept_ego_status_lookup():
    assert kept_uses_ego_status({"vlm": {}, "predict": {"prompt": {"use_ego_status": True}}}) is True
    assert kept_uses_ego_status({"predict": {"top_k": 2}}) is None


def test_build_ablation_table():
    def summ(l2, col):
        return {"metrics": {"uniad_noavg": {"KEPT": {"L2_1s": l2, "L2_2s": l2, "L2_3s": l2, "L2_avg": l2,
                                                      "Col_1s": col, "Col_2s": col, "Col_3s": col, "Col_avg": col}}}}

    runs = [{"labels": {"Top-K": k}, "summary": summ(0.7 + 0.01 * k, 0.2)} for k in range(3)]
    runs.append({"labels": {"Top-K": 3}, "table": pd.DataFrame([{"method": "KEPT", "protocol": "uniad_noavg",
                                                                  "L2_1s": 1.0, "L2_avg": 1.0}]),
                 "extra": {"Avg. Inf. Time (s)": 7.36}})
    df = build_ablation_table(runs)
    assert list(df["Top-K"]) == [0, 1, 2, 3]
    assert df.loc[2, "L2_avg"] == pytest.approx(0.72) and np.isnan(df.loc[3, "Col_avg"])
    assert df.loc[3, "Avg. Inf. Time (s)"] == 7.36
    with pytest.raises(ValueError, match="runs\\[0\\]"):
        build_ablation_table([{"labels": {"a": 1}, "summary": {"metrics": {}}}])

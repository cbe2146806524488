"""The evaluate stage end to end on the tiny demo artifacts, and export / score against its numbers."""

import html
import json
import re
import shutil
import subprocess
import tempfile

import numpy as np
import pandas as pd
import pytest

from _demo_artifacts import build_demo_artifacts
from kept_lib.evaluation.config import BaselinesConfig, EgoMLPConfig, EvaluateConfig
from kept_lib.evaluation.stage import run_baselines_stage, run_evaluate_stage
from kept_lib.engine.stage_api import ArtifactView, StageContext, StageInputError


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
    assert set(table.protocol) == {"uniad_noavg", "stp3_temavg", "kept_authors"}
    assert table.groupby("protocol").size().tolist() == [9, 9, 9]  # KEPT + 8 baselines
    kept = table[(table.method == "KEPT") & (table.protocol == "uniad_noavg")].iloc[0]
    assert kept.n_failed == 1 and kept.ego_status == False  # noqa: E712  (from the predict config)
    assert kept.input_protocol == "paper_no_ego" and kept.gt_command == True  # noqa: E712
    rows = table.set_index(["protocol", "method"])
    assert rows.loc[("uniad_noavg", "ego_mlp"), "ego_status"] == True  # noqa: E712
    assert rows.loc[("uniad_noavg", "constant_velocity_last_displacement"), "input_protocol"] == "no_command"
    assert summary["kept_input_protocol"] == "paper_no_ego" and summary["input_protocols"]["ego_mlp"] == "ego_no_command"
    md = (out / "table.md").read_text()
    assert "| KEPT† | paper_no_ego |" in md and "| ego_mlp* | ego_no_command |" in md and "| traj_mlp | no_command |" in md
    assert "KEPT input protocol: `paper_no_ego`" in md
    # stay-still L2 at 3 s = mean GT distance at step 6 (hand check from the clips file): the rear-axle point
    # under kept_authors, UniAD's point (stay-still maps to the t0 LiDAR origin) under uniad_noavg, the future
    # LiDAR origin under stp3_temavg (its TemAvg at 3 s: the mean over the 6 steps)
    clips = pd.read_parquet(parents["clips"].path / "test.parquet")
    d6 = np.hypot(np.stack(clips.fut_x)[:, 5], np.stack(clips.fut_y)[:, 5]).mean()
    ss = table[(table.method == "stay_still") & (table.protocol == "kept_authors")].iloc[0]
    assert ss.L2_3s == pytest.approx(d6)
    d6_sdc = np.hypot(np.stack(clips.fut_sdc_x)[:, 5], np.stack(clips.fut_sdc_y)[:, 5]).mean()
    ss = table[(table.method == "stay_still") & (table.protocol == "uniad_noavg")].iloc[0]
    assert ss.L2_3s == pytest.approx(d6_sdc)
    ade_lidar = np.hypot(np.stack(clips.fut_lidar_x), np.stack(clips.fut_lidar_y)).mean()
    ss = table[(table.method == "stay_still") & (table.protocol == "stp3_temavg")].iloc[0]
    assert ss.L2_3s == pytest.approx(ade_lidar)
    # KEPT's failed clip is scored as stay-still: its step errors equal the stay-still baseline's
    per_sample = pd.read_parquet(out / "per_sample.parquet")
    failed = json.loads((out / "sample_set.json").read_text())["failures"]
    assert failed == [{"clip_id": clips.clip_id[1], "reason": "json_decode", "fallback_used": False}]
    a = per_sample[(per_sample.clip_id == clips.clip_id[1]) & (per_sample.method == "KEPT")].l2.to_numpy()
    b = per_sample[(per_sample.clip_id == clips.clip_id[1]) & (per_sample.method == "stay_still")].l2.to_numpy()
    np.testing.assert_allclose(a, b)
    assert summary["kept_uniad_noavg_L2_avg"] == pytest.approx(kept.L2_avg)
    html = (out / "report.html").read_text()
    assert "KEPT input protocol: paper_no_ego" in html and "KEPT†" in html and "reads the future" in html
    assert html.count("data:image/png;base64,") == 1 + 2 * 2  # one per-horizon figure (all protocols) + (camera, BEV) per clip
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


def test_every_failure_policy_baseline_is_the_baseline(tmp_path, parents):
    # the failed clip (clip 1) is scored exactly as the baseline the policy names
    clips = pd.read_parquet(parents["clips"].path / "test.parquet")
    for policy in ("constant_velocity_current_speed", "constant_velocity_last_displacement"):
        (tmp_path / policy).mkdir()
        _, out = _run(tmp_path / policy, parents, failure_policy=policy, n_report_clips=0, exact_collision=False,
                      object_level_ratio=False, protocols=["uniad_noavg"])
        ps = pd.read_parquet(out / "per_sample.parquet")
        one = ps[ps.clip_id == clips.clip_id[1]]
        np.testing.assert_array_equal(one[one.method == "KEPT"].l2.to_numpy(), one[one.method == policy].l2.to_numpy())


def _forced_failures(tmp_path, parents):
    """The demo predict artifact with every clip failed a different way; clip 0's fallback is the GT itself."""
    clips = pd.read_parquet(parents["clips"].path / "test.parquet")
    pred = pd.read_parquet(parents["predict"].path / "predictions.parquet")
    gt_x, gt_y = list(clips.fut_x[0]), list(clips.fut_y[0])
    # 0: not parsed, the predict stage filled in a fallback (here the GT: a perfect score if it counted)
    pred.at[0, "parsed"], pred.at[0, "failure_reason"], pred.at[0, "fallback_used"] = False, "truncated", True
    pred.at[0, "pred_x"], pred.at[0, "pred_y"] = gt_x, gt_y
    pred.at[2, "pred_x"] = list(clips.fut_x[2])[:5]  # wrong length
    pred.at[3, "pred_y"] = [0.0, float("nan"), 0.0, 0.0, 0.0, 0.0]  # NaN
    pred.at[4, "pred_x"] = [353.7] * 6  # absurd
    view = ArtifactView("predict", "forced", tmp_path / "predict", parents["predict"].manifest)
    view.path.mkdir()
    pred.to_parquet(view.path / "predictions.parquet", index=False)
    return {**parents, "predict": view}


@pytest.mark.parametrize("policy, same_as", [("stay_still", "stay_still"),
                                             ("constant_velocity_current_speed", "constant_velocity_current_speed"),
                                             ("constant_velocity_last_displacement", "constant_velocity_last_displacement")])
def test_forced_failures_are_failures_in_table_and_report(tmp_path, parents, policy, same_as):
    forced = _forced_failures(tmp_path, parents)
    summary, out = _run(tmp_path, forced, failure_policy=policy, n_report_clips=1, object_level_ratio=False)
    expected = {"json_decode": 1, "not_finite": 1, "out_of_range": 1, "truncated": 1, "wrong_length": 1}
    assert summary["failures_by_reason"] == expected and summary["n_failed"] == 5 and summary["parse_rate"] == 0.0
    assert summary["n_fallback_used"] == 1
    ss = json.loads((out / "sample_set.json").read_text())
    assert ss["failures_by_reason"] == expected and ss["n_parsed"] == 0 and ss["n_fallback_used"] == 1
    assert {f["reason"] for f in ss["failures"]} == set(expected)
    table = pd.read_parquet(out / "table.parquet").set_index(["protocol", "method"])
    kept = table.loc[("uniad_noavg", "KEPT")]
    assert kept.n_failed == 5 and kept.parse_rate == 0.0 and kept.n_fallback_used == 1 and kept.failure_policy == policy
    assert json.loads(kept.failures_by_reason) == expected
    # every failure is scored as the policy's trajectory, not as the GT fallback predict filled in
    for col in ("L2_1s", "L2_2s", "L2_3s", "Col_avg"):
        assert kept[col] == pytest.approx(table.loc[("uniad_noavg", same_as), col])
    assert kept.L2_avg > 0.1
    md = (out / "table.md").read_text()
    assert "KEPT: 0 of 5 scored from its own output (parse rate 0.000); 5 failures" in md
    assert f"scored as `{policy}`" in md and "filled 1 with its fallback" in md
    html = (out / "report.html").read_text()
    assert "parse rate <b>0.000</b>" in html and "out_of_range 1" in html and "FAILED (" in html
    assert "KEPT: 0 of 5" in (out / "report.md").read_text()


def test_all_failed_and_excluded_is_an_input_error(tmp_path, parents):
    forced = _forced_failures(tmp_path, parents)
    with pytest.raises(StageInputError, match="every prediction failed"):
        _run(tmp_path, forced, failure_policy="exclude", n_report_clips=0)


def test_check_trajectory_names_every_defect():
    from kept_lib.evaluation.failures import check_predictions, check_trajectory

    ok = [1.0, 2, 3, 4, 5, 6]
    assert check_trajectory(ok, ok, 180.0)[1] is None
    assert check_trajectory(None, ok, 180.0) == (None, "missing")
    assert check_trajectory(ok[:5], ok[:5], 180.0) == (None, "wrong_length")
    assert check_trajectory(ok, ok[:4], 180.0) == (None, "wrong_length")
    assert check_trajectory(["a"] * 6, ok, 180.0) == (None, "bad_type")
    assert check_trajectory([[1, 2]] * 6, ok, 180.0) == (None, "wrong_length")
    assert check_trajectory([float("inf")] + ok[1:], ok, 180.0) == (None, "not_finite")
    assert check_trajectory([-180.5] + ok[1:], ok, 180.0) == (None, "out_of_range")
    arr, reasons = check_predictions([None, {"pred_x": ok, "pred_y": ok, "parsed": False}, {"pred_x": ok, "pred_y": ok}], 180.0)
    assert reasons == ["not_predicted", "not_parsed", None] and np.isnan(arr[:2]).all() and arr[2, 5, 0] == 6


@pytest.mark.parametrize("frame", ["ego", "lidar"])
@pytest.mark.parametrize("method, policy", [("KEPT", "stay_still"), ("KEPT", "exclude"), ("traj_mlp", "stay_still")])
def test_export_then_score_gives_the_evaluate_numbers(tmp_path, parents, frame, method, policy):
    from kept_lib.evaluation.config import EvaluateConfig
    from kept_lib.evaluation.export import export_predictions, read_prediction_file, score_predictions, write_prediction_file

    cfg = dict(failure_policy=policy, n_report_clips=0, object_level_ratio=False)
    summary, out = _run(tmp_path, parents, **cfg)
    evaluate = ArtifactView("evaluate", "e", out, {"config": {"evaluate": EvaluateConfig(**cfg).model_dump()}})
    obj, info = export_predictions(evaluate, parents, method, frame)
    clips = pd.read_parquet(parents["clips"].path / "test.parquet")
    assert set(obj) <= set(clips.sample_token) and info["n_omitted"] == (1 if method == "KEPT" else 0)
    assert all(len(v) == 6 and all(len(p) == 2 for p in v) for v in obj.values())
    if frame == "lidar":  # x right, y forward: the forward motion is along +y, 0.94 m ahead of the rear axle
        ego, _ = export_predictions(evaluate, parents, method, "ego")
        tok = next(iter(obj))
        assert obj[tok][5][1] == pytest.approx(ego[tok][5][0], abs=0.5) and obj[tok][5][1] != ego[tok][5][0]
        assert obj[tok][5][0] == pytest.approx(-ego[tok][5][1], abs=0.5)
    path = write_prediction_file(obj, tmp_path / f"{method}.json")
    table, sinfo = score_predictions(evaluate, parents, read_prediction_file(path), frame=frame, label=method)
    ours = pd.read_parquet(out / "table.parquet").set_index(["protocol", "method"])
    for _, row in table.iterrows():
        ref = ours.loc[(row.protocol, method)]
        for col in ("L2_1s", "L2_2s", "L2_3s", "L2_avg", "Col_1s", "Col_2s", "Col_3s", "Col_avg", "ColOBB_avg"):
            assert row[col] == pytest.approx(ref[col], rel=1e-9, abs=1e-9, nan_ok=True), (row.protocol, col)
        assert row.n_samples == ref.n_samples
    if method == "KEPT" and policy == "stay_still":  # the failure left out of the file is the same failure
        assert sinfo["n_failed"] == 1 and sinfo["failures_by_reason"] == {"not_predicted": 1}


def test_score_counts_bad_entries_and_refuses_bad_files(tmp_path, parents):
    from kept_lib.evaluation.config import EvaluateConfig
    from kept_lib.evaluation.export import read_prediction_file, score_predictions

    cfg = dict(n_report_clips=0, object_level_ratio=False, exact_collision=False)
    _, out = _run(tmp_path, parents, **cfg)
    evaluate = ArtifactView("evaluate", "e", out, {"config": {"evaluate": EvaluateConfig(**cfg).model_dump()}})
    toks = pd.read_parquet(parents["clips"].path / "test.parquet").sample_token.tolist()
    good = [[1.0 * t, 0.0] for t in range(1, 7)]
    entries = {toks[0]: good, toks[1]: good[:5], toks[2]: [[float("nan"), 0.0]] + good[1:], toks[3]: [[900.0, 0.0]] * 6,
               "someone-elses-token": good}
    table, info = score_predictions(evaluate, parents, entries, label="other")
    assert info["failures_by_reason"] == {"not_finite": 1, "not_predicted": 1, "out_of_range": 1, "wrong_length": 1}
    assert info["n_ignored_tokens"] == 1 and table.n_failed.tolist() == [4] * len(EvaluateConfig().protocols)
    with pytest.raises(StageInputError, match="none of its 1 sample tokens"):
        score_predictions(evaluate, parents, {"nope": good})
    pq_path = tmp_path / "other.parquet"  # the same entries as Parquet: the same failures
    pd.DataFrame({"sample_token": list(entries), "pred_x": [[p[0] for p in v] for v in entries.values()],
                  "pred_y": [[p[1] for p in v] for v in entries.values()]}).to_parquet(pq_path)
    _, pinfo = score_predictions(evaluate, parents, read_prediction_file(pq_path), label="other")
    assert pinfo["failures_by_reason"] == info["failures_by_reason"]
    for text, match in [("{not json", "not a JSON file"), ("[1, 2]", "expected a JSON object"), ("{}", "no predictions")]:
        (tmp_path / "bad.json").write_text(text)
        with pytest.raises(StageInputError, match=match):
            read_prediction_file(tmp_path / "bad.json")


@pytest.mark.slow
@pytest.mark.skipif(not shutil.which("chromium"), reason="needs Debian's chromium (apt-get install -y chromium)")
def test_the_report_fits_a_laptop_page_in_a_real_browser(tmp_path, parents):
    """Headless Chromium at 1366 px: no table is wider than the column it sits in, the page does not scroll
    sideways (the metric table used to run off the page at parse_rate, n_fallback_used, failure_policy)."""
    _, out = _run(tmp_path, parents, n_report_clips=1)
    probe = out / "probe.html"
    measure = ("<script>document.title = JSON.stringify({page: document.documentElement.scrollWidth, "
               "view: window.innerWidth, tables: [...document.querySelectorAll('table')].map("
               "t => [t.scrollWidth, t.parentElement.clientWidth])})</script></body>")
    probe.write_text((out / "report.html").read_text().replace("</body>", measure), encoding="utf-8")
    with tempfile.TemporaryDirectory() as profile:
        dom = subprocess.run([shutil.which("chromium"), "--headless", "--no-sandbox", "--disable-gpu",
                              "--disable-background-networking", "--disable-component-update", "--disable-sync",
                              "--no-first-run", f"--user-data-dir={profile}", "--window-size=1366,900",
                              "--dump-dom", probe.as_uri()], capture_output=True, text=True, timeout=180).stdout
    layout = json.loads(html.unescape(re.search(r"<title>(.*?)</title>", dom, re.S).group(1)))
    assert layout["view"] == 1366 and layout["tables"], layout
    assert layout["page"] <= layout["view"], layout
    for width, room in layout["tables"]:
        assert width <= room, layout


def test_the_generation_latency_comes_from_predicts_manifest_never_a_content_file(tmp_path, parents):
    """A timing is no content (docs/reproducibility.md): evaluate's summary takes predict's ``latency_s_mean``
    from its manifest, and neither the report nor the tables name it."""
    timed = dict(parents)
    p = parents["predict"]
    timed["predict"] = ArtifactView(p.stage, p.key, p.path, {**p.manifest, "summary": {"latency_s_mean": 0.731}})
    summary, out = _run(tmp_path, timed, n_report_clips=0, object_level_ratio=False, exact_collision=False)
    assert summary["kept_latency_s_mean"] == pytest.approx(0.731)
    for name in ("report.html", "report.md", "table.md"):
        assert "0.731" not in (out / name).read_text() and "latency" not in (out / name).read_text().lower()

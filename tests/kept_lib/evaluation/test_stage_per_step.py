"""per_step.parquet (and the per-horizon charts drawn from it) use the same sample set as the table."""

import numpy as np
import pandas as pd
import pytest

from _demo_artifacts import build_demo_artifacts
from kept_lib.evaluation.config import BaselinesConfig, EgoMLPConfig, EvaluateConfig, get_protocol
from kept_lib.evaluation.metrics import reduce_horizons
from kept_lib.evaluation.stage import run_baselines_stage, run_evaluate_stage
from kept_lib.engine.stage_api import ArtifactView, StageContext


def test_per_step_vectors_reduce_to_the_table_on_a_partial_clip(tmp_path):
    views = build_demo_artifacts(tmp_path, n_test=5, n_finetune=20)
    test_file = views["clips"].path / "test.parquet"
    clips = pd.read_parquet(test_file)
    # clip 0 ends after 2 future steps: UniAD keeps it (masked), ST-P3 / VAD drop it
    valid = np.stack(clips.fut_valid).astype(bool)
    valid[0, 2:] = False
    fx, fy = np.stack(clips.fut_x), np.stack(clips.fut_y)
    fx[0, 2:], fy[0, 2:] = np.nan, np.nan
    clips["fut_valid"], clips["fut_x"], clips["fut_y"] = list(valid), list(fx), list(fy)
    clips.to_parquet(test_file, index=False)

    out_b = tmp_path / "baselines" / "k"
    out_b.mkdir(parents=True)
    cfg_b = BaselinesConfig(methods=["stay_still", "constant_velocity_current_speed"], mlp=EgoMLPConfig(epochs=1, hidden_dim=8))
    s = run_baselines_stage(StageContext("baselines", cfg_b, {"clips": views["clips"], "retrieve": views["retrieve"]},
                                         out_b, show_progress=False))
    views["baselines"] = ArtifactView("baselines", "k", out_b, {"summary": s})
    out = tmp_path / "evaluate"
    out.mkdir()
    cfg = EvaluateConfig(protocols=["uniad_noavg", "stp3_temavg"], n_report_clips=0, exact_collision=False,
                         object_level_ratio=False)
    run_evaluate_stage(StageContext("evaluate", cfg, dict(views), out, show_progress=False))

    table = pd.read_parquet(out / "table.parquet").set_index(["protocol", "method"])
    per_step = pd.read_parquet(out / "per_step.parquet")
    assert table.loc[("uniad_noavg", "stay_still"), "n_samples"] == 5
    assert table.loc[("stp3_temavg", "stay_still"), "n_samples"] == 4
    for (proto, method), g in per_step.groupby(["protocol", "method"]):
        g = g.sort_values("step")
        row = table.loc[(proto, method)]
        assert (g["n_samples"] == row["n_samples"]).all()
        mode = get_protocol(proto).horizon_mode
        for metric in ("L2", "Col"):
            reduced = reduce_horizons(g[metric].to_numpy(), mode)
            for k in ("1s", "2s", "3s", "avg"):
                assert reduced[k] == pytest.approx(row[f"{metric}_{k}"], abs=1e-9), (proto, method, metric, k)

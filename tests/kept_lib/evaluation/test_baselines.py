import numpy as np
import pandas as pd
import pytest

from _demo_artifacts import build_demo_artifacts
from kept_lib.evaluation.baselines import (
    BASELINE_INPUTS,
    USES_EGO_STATUS,
    constant_velocity_current_speed,
    constant_velocity_last_displacement,
    constant_velocity_yaw_rate,
    retrieval_mean,
)
from kept_lib.evaluation.config import BASELINE_METHODS, BaselinesConfig, EgoMLPConfig, EvaluateConfig
from kept_lib.evaluation.mlp_baseline import load_mlp, mlp_features, predict_mlp
from kept_lib.evaluation.stage import run_baselines_stage
from kept_lib.engine.stage_api import StageContext, StageInputError


def test_constant_velocity_and_ctrv():
    cv = constant_velocity_current_speed(np.array([2.0]))
    np.testing.assert_allclose(cv[0, :, 0], [1, 2, 3, 4, 5, 6])
    np.testing.assert_allclose(cv[0, :, 1], 0)
    # quarter circle: v = pi/2 m/s, w = pi/6 rad/s -> after 3 s, heading pi/2, radius 3 m -> (3, 3)
    ctrv = constant_velocity_yaw_rate(np.array([np.pi / 2]), np.array([np.pi / 6]))
    np.testing.assert_allclose(ctrv[0, -1], [3.0, 3.0], atol=1e-12)
    # below eps: straight
    np.testing.assert_allclose(constant_velocity_yaw_rate(np.array([2.0]), np.array([1e-5])), cv)


def test_the_two_constant_velocity_baselines_read_different_inputs():
    # a car that slid 0.4 m left over the last 0.5 s at 3 m/s forward, and now reports 5 m/s (braking would
    # make them differ too): the last displacement repeats (1.5, 0.4); the current speed goes straight at 5
    t = np.arange(-6, 1)[None] * 0.5
    hx, hy = 3.0 * t, 0.8 * t
    last = constant_velocity_last_displacement(hx, hy)
    np.testing.assert_allclose(last[0], np.stack([1.5 * np.arange(1, 7), 0.4 * np.arange(1, 7)], -1))
    np.testing.assert_allclose(constant_velocity_current_speed(np.array([5.0]))[0, :, 0], 2.5 * np.arange(1, 7))
    np.testing.assert_array_equal(constant_velocity_last_displacement(np.zeros(7), np.zeros(7)), 0.0)  # standing
    # which one reads the ego status (the table's *), and every baseline has an input protocol
    assert USES_EGO_STATUS["constant_velocity_current_speed"] and not USES_EGO_STATUS["constant_velocity_last_displacement"]
    assert set(BASELINE_INPUTS) == set(BASELINE_METHODS)


@pytest.mark.parametrize("field", ["methods", "failure_policy"])
def test_the_ambiguous_name_is_refused_with_both_names(field):
    from pydantic import ValidationError

    model = BaselinesConfig if field == "methods" else EvaluateConfig
    with pytest.raises(ValidationError, match="constant_velocity_current_speed.*constant_velocity_last_displacement"):
        model(**{field: ["constant_velocity"] if field == "methods" else "constant_velocity"})


def test_retrieval_mean():
    nx = np.stack([np.full((2, 6), 1.0), np.full((2, 6), 3.0)], 1)  # [N=2, K=2, 6]
    ny = np.zeros_like(nx)
    np.testing.assert_allclose(retrieval_mean(nx, ny, 1)[..., 0], 1.0)
    np.testing.assert_allclose(retrieval_mean(nx, ny, None)[..., 0], 2.0)


def _ctx(tmp_path, views, cfg):
    out = tmp_path / "out"
    out.mkdir()
    return StageContext("baselines", cfg, {"clips": views["clips"], "retrieve": views["retrieve"]}, out, show_progress=False)


def test_baselines_stage(tmp_path):
    views = build_demo_artifacts(tmp_path / "a", n_test=4, n_finetune=30)
    cfg = BaselinesConfig(mlp=EgoMLPConfig(epochs=40, hidden_dim=32, seed=3))
    ctx = _ctx(tmp_path, views, cfg)
    s = run_baselines_stage(ctx)
    assert s["n_clips"] == {"test": 4} and s["retrieval_mean_k"] == {"test": 3}
    assert s["ego_mlp_train_l1_m"] < s["traj_mlp_train_l1_m"]  # ego status helps on accelerating clips
    for m in cfg.methods:
        df = pd.read_parquet(ctx.out_dir / "predictions" / f"{m}.parquet")
        assert list(df.columns) == ["clip_id", "subset", "pred_x", "pred_y"] and len(df) == 4
        assert all(len(v) == 6 for v in df.pred_x)
    # the weights round-trip through safetensors and reproduce the stage's predictions
    model, ego = load_mlp(ctx.out_dir / "mlp" / "ego_mlp.safetensors")
    test = pd.read_parquet(views["clips"].path / "test.parquet")
    p = predict_mlp(model, mlp_features(test, ego))
    df = pd.read_parquet(ctx.out_dir / "predictions" / "ego_mlp.parquet")
    np.testing.assert_allclose(p[..., 0], np.stack(df.pred_x), rtol=1e-6)
    # seeded: a second run gives the same loss
    s2 = run_baselines_stage(_ctx(tmp_path / "b", views, cfg) if (tmp_path / "b").mkdir() is None else None)
    assert s2["ego_mlp_train_l1_m"] == pytest.approx(s["ego_mlp_train_l1_m"], rel=1e-6)


def test_baselines_missing_retrieval_raises(tmp_path):
    views = build_demo_artifacts(tmp_path / "a", n_test=3, n_finetune=10)
    (views["retrieve"].path / "test.parquet").unlink()
    cfg = BaselinesConfig(methods=["retrieval_top1"])
    with pytest.raises(StageInputError, match="test.parquet"):
        run_baselines_stage(_ctx(tmp_path, views, cfg))

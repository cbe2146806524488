"""Hand-computed L2 / NoAvg / TemAvg values (planning-metrics.md §9)."""

import numpy as np
import pytest

from kept_lib.evaluation.config import get_protocol
from kept_lib.evaluation.metrics import (
    fill_failed,
    l2_per_step,
    per_step_mean,
    reduce_horizons,
    score_protocol,
)

UNIAD = get_protocol("uniad_noavg")
STP3 = get_protocol("stp3_temavg")


def test_l2_small_arrays():
    gt = np.zeros((2, 6, 2))
    pred = np.zeros((2, 6, 2))
    pred[0, :, 0] = 3.0
    pred[0, :, 1] = 4.0  # 3-4-5 triangle
    pred[1, 2] = [1.0, 1.0]
    err = l2_per_step(pred, gt)
    assert err.shape == (2, 6)
    np.testing.assert_allclose(err[0], 5.0)
    np.testing.assert_allclose(err[1], [0, 0, np.sqrt(2), 0, 0, 0])


def test_l2_invalid_is_nan_and_shape_checked():
    valid = np.ones((1, 6), bool)
    valid[0, 5] = False
    err = l2_per_step(np.ones((1, 6, 2)), np.zeros((1, 6, 2)), valid)
    assert np.isnan(err[0, 5]) and np.isclose(err[0, 0], np.sqrt(2))
    with pytest.raises(ValueError, match="shape"):
        l2_per_step(np.zeros((1, 6, 3)), np.zeros((1, 6, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        l2_per_step(np.full((1, 6, 2), np.nan), np.zeros((1, 6, 2)))


def test_pred_equals_gt_is_zero():
    gt = np.random.RandomState(0).normal(size=(3, 6, 2))
    s = score_protocol(l2_per_step(gt, gt), np.ones((3, 6), bool), UNIAD, np.zeros((3, 6), bool))
    assert all(s[k] == 0 for k in s if k != "n_samples")


def test_constant_offset_same_under_both():
    d = 0.7
    err = np.full((4, 6), d)
    for mode in ("noavg", "temavg"):
        r = reduce_horizons(per_step_mean(err, np.ones((4, 6), bool)), mode)
        assert r == pytest.approx({"1s": d, "2s": d, "3s": d, "avg": d})


def test_linear_error_noavg_vs_temavg():
    a = 0.1
    L = a * np.arange(1, 7)
    assert reduce_horizons(L, "noavg") == pytest.approx({"1s": 0.2, "2s": 0.4, "3s": 0.6, "avg": 0.4})
    assert reduce_horizons(L, "temavg") == pytest.approx({"1s": 0.15, "2s": 0.25, "3s": 0.35, "avg": 0.25})


def test_two_sample_protocols_with_uniad_masking():
    # sample 0: valid steps 1-3 only, error 1 m everywhere; sample 1: perfect.
    pred = np.zeros((2, 6, 2))
    pred[0, :, 0] = 1.0
    gt = np.zeros((2, 6, 2))
    valid = np.ones((2, 6), bool)
    valid[0, 3:] = False
    err = l2_per_step(pred, gt, valid)
    np.testing.assert_allclose(per_step_mean(err, valid), [0.5, 0.5, 0.5, 0, 0, 0])
    u = score_protocol(err, valid, UNIAD)
    assert u["n_samples"] == 2
    assert (u["L2_1s"], u["L2_2s"], u["L2_3s"]) == pytest.approx((0.5, 0.0, 0.0))
    # TemAvg with UniAD masking (same vectors, mean reduction)
    t = reduce_horizons(per_step_mean(err, valid), "temavg")
    assert (t["1s"], t["2s"]) == pytest.approx((0.5, 0.375))
    # ST-P3 / VAD: complete futures only -> the partial sample is dropped, the perfect one remains
    s = score_protocol(err, valid, STP3)
    assert s["n_samples"] == 1 and s["L2_avg"] == 0.0


def test_collision_percent_and_temavg_two_ways():
    rng = np.random.RandomState(1)
    err = rng.uniform(0, 2, (5, 6))
    valid = np.ones((5, 6), bool)
    hit = np.zeros((5, 6), bool)
    hit[0, 5] = True  # one hit at 3 s
    u = score_protocol(err, valid, UNIAD, hit)
    assert u["Col_3s"] == pytest.approx(20.0) and u["Col_1s"] == 0.0 and u["Col_avg"] == pytest.approx(20 / 3)
    s = score_protocol(err, valid, STP3, hit)
    assert s["Col_3s"] == pytest.approx(20.0 / 6)
    # TemAvg = mean of per-step means = mean of per-sample ADE up to 2k (§9.8)
    for k in (1, 2, 3):
        assert s[f"L2_{k}s"] == pytest.approx(err[:, : 2 * k].mean(1).mean(), abs=1e-12)


def test_failure_penalty_stay_still():
    gt = np.zeros((2, 6, 2))
    gt[:, :, 0] = np.arange(1, 7)  # 2 m/s straight
    pred = gt.copy()
    pred[1] = np.nan  # failed parse
    filled = fill_failed(pred, np.array([False, True]), np.zeros_like(pred))
    s = score_protocol(l2_per_step(filled, gt), np.ones((2, 6), bool), UNIAD)
    # the failed sample scores |gt| at each step: 2, 4, 6 m at 1, 2, 3 s, halved by the perfect one
    assert (s["L2_1s"], s["L2_2s"], s["L2_3s"]) == pytest.approx((1.0, 2.0, 3.0))


def test_collision_at_missing_gt_step_never_counts_and_sample_stays_in_denominator():
    err = np.zeros((2, 6))
    err[1] = 2.0  # the complete sample is 2 m off everywhere
    valid = np.ones((2, 6), bool)
    valid[0, 3:] = False
    hit = np.zeros((2, 6), bool)
    hit[0, 3:] = True  # raw hits only at the missing steps of sample 0
    hit[1, 5] = True
    u = score_protocol(err, valid, UNIAD, hit)
    # denominator 2 at every step, also where sample 0 is missing
    assert (u["L2_1s"], u["L2_2s"], u["L2_3s"]) == pytest.approx((1.0, 1.0, 1.0))
    assert (u["Col_1s"], u["Col_2s"], u["Col_3s"]) == pytest.approx((0.0, 0.0, 50.0))
    so_far = score_protocol(err, valid, UNIAD.model_copy(update={"any_collision_so_far": True}), hit)
    assert (so_far["Col_1s"], so_far["Col_2s"], so_far["Col_3s"]) == pytest.approx((0.0, 0.0, 50.0))


def test_valid_steps_mean_skips_missing_steps_like_eval_L2():
    """kept_authors: a step without a future sample leaves numerator and denominator (a naive loop as reference)."""
    rng = np.random.default_rng(3)
    err = rng.uniform(0, 3, (50, 6))
    valid = rng.random((50, 6)) < 0.7
    valid[:, 0] = True
    ref = [np.mean([err[i, t] for i in range(50) if valid[i, t]]) for t in range(6)]
    out = score_protocol(np.where(valid, err, np.nan), valid, get_protocol("kept_authors"),
                         col_per_step=np.linspace(0.01, 0.06, 6))
    assert out["n_samples"] == 50
    for k in (1, 2, 3):
        assert out[f"L2_{k}s"] == pytest.approx(ref[2 * k - 1], rel=1e-12)
        assert out[f"Col_{k}s"] == pytest.approx(100 * np.linspace(0.01, 0.06, 6)[2 * k - 1], rel=1e-12)
    # UniAD's masking on the same numbers divides by every sample instead
    assert score_protocol(np.where(valid, err, np.nan), valid, UNIAD)["L2_3s"] < out["L2_3s"]

"""Retrieval-quality measure on hand-made arrays."""

from __future__ import annotations

import numpy as np
import pytest
from _encoder_helpers import single_torch_thread

from kept_lib.video_encoder.quality import (effective_rank, futures, knn_future_ade, paired_gain, pairwise_ade,
                                           retrieval_errors, retrieval_quality)

__all__ = ["single_torch_thread"]  # autouse fixture: one torch thread per test


def test_pairwise_ade_hand_computed():
    q = np.zeros((1, 6, 2))
    k = np.stack([np.zeros((6, 2)), np.tile([3.0, 4.0], (6, 1))])  # distances 0 and 5 at every step
    np.testing.assert_allclose(pairwise_ade(q, k), [[0.0, 5.0]])


def test_retrieval_quality_orders_nearest_random_oracle():
    rng = np.random.RandomState(0)
    kb_fut = rng.randn(20, 6, 2) * 5
    q_fut = kb_fut[:5] + 0.1 * rng.randn(5, 6, 2)
    kb_emb = np.eye(20)[:, :20]
    perfect = retrieval_quality(kb_emb[:5], q_fut, kb_emb, kb_fut)  # embeddings point at the right kb clip
    assert perfect["nearest"] == pytest.approx(perfect["oracle"])
    assert perfect["oracle"] < perfect["random"]
    wrong = retrieval_quality(kb_emb[10:15], q_fut, kb_emb, kb_fut)
    assert wrong["nearest"] > perfect["nearest"]


def test_futures_stacks_lists():
    f = futures([[1, 2, 3, 4, 5, 6]], [[0, 0, 0, 0, 0, 1]])
    assert f.shape == (1, 6, 2) and f[0, 5].tolist() == [6, 1]


def test_knn_future_ade_hand_computed():
    # database futures: constant offsets of 0, 1, 2 and 10 m along x; query future at 0
    db_fut = np.stack([np.tile([d, 0.0], (6, 1)) for d in (0.0, 1.0, 2.0, 10.0)])
    q_fut = np.zeros((2, 6, 2))
    db_emb = np.eye(4)
    # query 0 is most similar to db 3 (10 m), then db 1 (1 m); query 1 to db 0 (0 m), then db 2 (2 m)
    q_emb = np.array([[0.0, 0.6, 0.0, 0.8], [0.8, 0.0, 0.6, 0.0]])
    assert knn_future_ade(q_emb, q_fut, db_emb, db_fut, k=1) == pytest.approx((10.0 + 0.0) / 2)
    assert knn_future_ade(q_emb, q_fut, db_emb, db_fut, k=2) == pytest.approx(((10.0 + 1.0) / 2 + (0.0 + 2.0) / 2) / 2)
    assert knn_future_ade(q_emb, q_fut, db_emb, db_fut, k=4) == pytest.approx(13.0 / 4)  # every row: the kb mean
    k1 = retrieval_quality(q_emb, q_fut, db_emb, db_fut)["nearest"]
    assert knn_future_ade(q_emb, q_fut, db_emb, db_fut, k=1) == pytest.approx(k1)
    with pytest.raises(ValueError, match="k must be"):
        knn_future_ade(q_emb, q_fut, db_emb, db_fut, k=5)
    with pytest.raises(ValueError, match="matching"):
        knn_future_ade(q_emb, q_fut[:1], db_emb, db_fut)


def test_effective_rank_hand_computed():
    # centred rows +-e1, +-e2 with equal spread: two equal singular values -> exp(log 2) = 2
    two = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]])
    assert effective_rank(two) == pytest.approx(2.0)
    line = np.outer(np.arange(5.0), [0.6, 0.8])  # every row on one line: collapse
    assert effective_rank(line) == pytest.approx(1.0)
    # singular values 3 and 1 (rows +-3 e1, +-1 e2, scaled by 1/sqrt 2): p = (3/4, 1/4)
    uneven = np.array([[3.0, 0], [-3.0, 0], [0, 1.0], [0, -1.0]])
    assert effective_rank(uneven) == pytest.approx(np.exp(-(0.75 * np.log(0.75) + 0.25 * np.log(0.25))))
    assert effective_rank(np.ones((3, 4))) == 1.0
    with pytest.raises(ValueError, match="N >= 2"):
        effective_rank(np.ones((1, 4)))


def test_retrieval_errors_per_query_hand_computed():
    # database futures: constant offsets of 0, 1, 2 and 10 m along x; query futures at 0 and at 2 m
    db_fut = np.stack([np.tile([d, 0.0], (6, 1)) for d in (0.0, 1.0, 2.0, 10.0)])
    q_fut = np.stack([np.zeros((6, 2)), np.tile([2.0, 0.0], (6, 1))])
    db_emb = np.eye(4)
    q_emb = np.array([[0.0, 0.6, 0.0, 0.8], [0.8, 0.0, 0.6, 0.0]])  # nearest: db 3, then db 0
    errors = retrieval_errors(q_emb, q_fut, db_emb, db_fut)
    np.testing.assert_allclose(errors["nearest"], [10.0, 2.0])
    np.testing.assert_array_equal(errors["nearest_index"], [3, 0])
    np.testing.assert_allclose(errors["random"], [13.0 / 4, (2 + 1 + 0 + 8) / 4])
    np.testing.assert_allclose(errors["oracle"], [0.0, 0.0])
    means = retrieval_quality(q_emb, q_fut, db_emb, db_fut)
    assert means == pytest.approx({"nearest": 6.0, "random": (13.0 / 4 + 11.0 / 4) / 2, "oracle": 0.0})


def test_paired_gain_hand_computed():
    # per-run relative changes -10 %, -20 %, 0 %: mean -10, sd 10, t(0.975, 2) = 4.302653
    out = paired_gain([0.9, 0.8, 1.0], [1.0, 1.0, 1.0])
    half = 4.302653 * 10.0 / np.sqrt(3)
    assert out["n"] == 3 and out["wins"] == 2  # 1.0 is not below 1.0
    assert out["mean_pct"] == pytest.approx(-10.0)
    assert out["ci_low_pct"] == pytest.approx(-10.0 - half, rel=1e-5)
    assert out["ci_high_pct"] == pytest.approx(-10.0 + half, rel=1e-5)
    assert out["worst_pct"] == pytest.approx(0.0)
    # t = -10 / (10 / sqrt 3) = -sqrt 3 on 2 degrees of freedom: two-sided p = 1 - sqrt(3 / 5) (closed form
    # for 2 dof: P(|T| > t) = 1 - t / sqrt(t^2 + 2))
    assert out["p_value"] == pytest.approx(1 - np.sqrt(3) / np.sqrt(5), rel=1e-6)
    # relative, not absolute: halving a 4 m baseline and a 1 m baseline are the same -50 %
    assert paired_gain([2.0, 0.5], [4.0, 1.0])["mean_pct"] == pytest.approx(-50.0)
    single = paired_gain([1.5], [1.0])
    assert single["mean_pct"] == pytest.approx(50.0) and np.isnan(single["ci_low_pct"]) and single["wins"] == 0
    assert np.isnan(single["p_value"])
    same = paired_gain([0.5, 1.0], [1.0, 2.0])  # identical changes: no spread, no interval
    assert same["mean_pct"] == pytest.approx(-50.0) and np.isnan(same["ci_high_pct"]) and same["wins"] == 2
    with pytest.raises(ValueError, match="equal-length"):
        paired_gain([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="positive"):
        paired_gain([1.0], [0.0])

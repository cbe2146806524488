"""Retrieval-quality measure on hand-made arrays."""

from __future__ import annotations

import numpy as np
import pytest
from _encoder_helpers import single_torch_thread

from kept_lib.video_encoder.quality import futures, pairwise_ade, retrieval_quality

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

"""Hard-negative InfoNCE and the FIFO queue against brute-force references."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _encoder_helpers import single_torch_thread
import torch

from kept_lib.video_encoder.losses import (
    FeatureQueue,
    HardNegativeInfoNCE,
    hard_negative_indices,
    hard_negative_infonce,
    negative_candidates,
)

__all__ = ["single_torch_thread"]  # autouse fixture: one torch thread per test


def _unit(n, m, seed):
    return torch.nn.functional.normalize(torch.randn(n, m, generator=torch.Generator().manual_seed(seed)), dim=1)


def _brute_force(z1, z2, queue, k, tau, include_positive):
    """Per anchor: list the paper's negative set explicitly, sort, keep K, evaluate eq. 20."""
    b = z1.shape[0]
    losses, chosen = [], []
    for i in range(b):
        pool = []
        for kk, z in ((1, z1), (2, z2)):
            for j in range(b):
                if j != i or kk == 2:  # {z_j^k : j != i or k = 2}
                    if not include_positive and j == i and kk == 2:
                        continue
                    pool.append(((kk - 1) * b + j, float(z1[i] @ z[j])))
        for q in range(len(queue)):
            pool.append((2 * b + q, float(z1[i] @ queue[q])))
        pool.sort(key=lambda t: -t[1])
        top = pool[:k]
        chosen.append({c for c, _ in top})
        pos = float(z1[i] @ z2[i]) / tau
        denom = math.exp(pos) + sum(math.exp(s / tau) for _, s in top)
        losses.append(-math.log(math.exp(pos) / denom))
    return float(np.mean(losses)), chosen


@pytest.mark.parametrize("include_positive", [True, False])
@pytest.mark.parametrize("b, q, k", [(4, 0, 3), (4, 7, 5), (6, 20, 10), (3, 0, 10)])
def test_hard_negatives_equal_brute_force(b, q, k, include_positive):
    z1, z2 = _unit(b, 16, 0), _unit(b, 16, 1)
    queue = _unit(q, 16, 2)
    sims, allowed = negative_candidates(z1, z2, queue, include_positive)
    idx = hard_negative_indices(sims, allowed, k)
    expected_loss, expected_sets = _brute_force(z1, z2, queue, k, 0.07, include_positive)
    assert [set(r.tolist()) for r in idx] == expected_sets
    out = hard_negative_infonce(z1, z2, queue, temperature=0.07, k=k, include_positive=include_positive)
    assert out["loss"].item() == pytest.approx(expected_loss, rel=1e-5)
    n_cand = 2 * b - 1 - (0 if include_positive else 1) + q
    assert out["n_negatives"].item() == min(k, n_cand)


def test_anchor_itself_never_a_negative():
    z = _unit(5, 8, 3)
    sims, allowed = negative_candidates(z, z, None, include_positive=False)
    idx = hard_negative_indices(sims, allowed, 100)
    for i, row in enumerate(idx.tolist()):
        assert i not in row and 5 + i not in row


def test_queue_starts_empty_is_fifo_and_capped():
    q = FeatureQueue(capacity=5, dim=2)
    assert len(q) == 0
    for step in range(4):  # batches of 2 rows tagged (step, row)
        q.enqueue(torch.tensor([[step, 0.0], [step, 1.0]]))
        assert len(q) == min(2 * (step + 1), 5)
    assert q.tensor().tolist() == [[1, 1], [2, 0], [2, 1], [3, 0], [3, 1]]  # oldest first, oldest dropped


def test_queue_stores_detached_copies_and_zero_capacity():
    z = torch.randn(3, 4, requires_grad=True)
    q = FeatureQueue(8, 4)
    q.enqueue(z)
    assert not q.tensor().requires_grad
    with torch.no_grad():
        z.add_(1.0)
    assert not torch.equal(q.tensor(), z.detach())
    empty = FeatureQueue(0, 4)
    empty.enqueue(z)
    assert len(empty) == 0
    with pytest.raises(ValueError, match="enqueue"):
        q.enqueue(torch.randn(3, 5))


def test_loss_module_enqueues_after_the_loss():
    loss_fn = HardNegativeInfoNCE(dim=8, k=4, queue_size=6).train()
    z1, z2 = _unit(4, 8, 4), _unit(4, 8, 5)
    first = loss_fn(z1, z2)
    assert len(loss_fn.queue) == 4
    expected = hard_negative_infonce(z1, z2, None, k=4)["loss"]
    assert first["loss"].item() == pytest.approx(expected.item())
    loss_fn(z1, z2)
    assert len(loss_fn.queue) == 6
    loss_fn.eval()
    loss_fn(z1, z2)
    assert len(loss_fn.queue) == 6  # eval never enqueues


def test_gradient_flows_to_both_views_not_queue():
    z1 = _unit(4, 8, 6).requires_grad_()
    z2 = _unit(4, 8, 7).requires_grad_()
    queue = _unit(5, 8, 8).requires_grad_()
    hard_negative_infonce(z1, z2, queue.detach(), k=6)["loss"].backward()
    assert z1.grad.abs().sum() > 0 and z2.grad.abs().sum() > 0
    assert queue.grad is None


def test_loss_is_lower_for_aligned_views():
    z = _unit(8, 16, 9)
    aligned = hard_negative_infonce(z, z, k=10, include_positive=False)["loss"]
    random = hard_negative_infonce(z, _unit(8, 16, 10), k=10, include_positive=False)["loss"]
    assert aligned < random

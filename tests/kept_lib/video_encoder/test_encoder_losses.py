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


def _brute_force_masked(z1, z2, queue, k, tau, include_positive, groups, times, q_groups, q_times, window):
    """Like _brute_force, but a candidate of the anchor's scene (within ``window`` keyframes) is never a negative."""
    b = z1.shape[0]
    cand = [(kk, j, z[j], int(groups[j]), int(times[j])) for kk, z in ((1, z1), (2, z2)) for j in range(b)]
    cand += [(3, q, queue[q], int(q_groups[q]), int(q_times[q])) for q in range(len(queue))]
    losses, chosen = [], []
    for i in range(b):
        pool = []
        for col, (kk, j, z, g, t) in enumerate(cand):
            if kk == 1 and j == i:
                continue  # the anchor itself
            if not include_positive and kk == 2 and j == i:
                continue
            if g >= 0 and g == int(groups[i]) and (window is None or abs(t - int(times[i])) <= window):
                continue  # same scene (within the window): a false negative
            pool.append((col, float(z1[i] @ z)))
        pool.sort(key=lambda t: -t[1])
        top = pool[:k]
        chosen.append({c for c, _ in top})
        pos = float(z1[i] @ z2[i]) / tau
        denom = math.exp(pos) + sum(math.exp(s / tau) for _, s in top)
        losses.append(-math.log(math.exp(pos) / denom))
    return float(np.mean(losses)), chosen


@pytest.mark.parametrize("window", [None, 0, 2])
@pytest.mark.parametrize("include_positive", [True, False])
@pytest.mark.parametrize("b, q, k", [(4, 0, 3), (6, 9, 5), (6, 20, 10), (3, 0, 10)])
def test_masked_hard_negatives_equal_brute_force(b, q, k, include_positive, window):
    z1, z2, queue = _unit(b, 16, 11), _unit(b, 16, 12), _unit(q, 16, 13)
    rng = np.random.default_rng(b * 100 + q)
    groups = torch.as_tensor(rng.integers(0, 3, size=b))  # several rows share a scene
    times = torch.as_tensor(rng.integers(0, 6, size=b))
    q_groups = torch.as_tensor(rng.integers(-1, 3, size=q))  # -1: queue rows enqueued without a scene id
    q_times = torch.as_tensor(rng.integers(0, 6, size=q))
    kw = dict(groups=groups, times=times, queue_groups=q_groups, queue_times=q_times, window=window)
    sims, allowed = negative_candidates(z1, z2, queue, include_positive, **kw)
    idx = hard_negative_indices(sims, allowed, k)
    valid = allowed.gather(1, idx)
    expected_loss, expected_sets = _brute_force_masked(z1, z2, queue, k, 0.07, include_positive, groups, times,
                                                       q_groups, q_times, window)
    assert [set(r[v].tolist()) for r, v in zip(idx, valid)] == expected_sets
    out = hard_negative_infonce(z1, z2, queue, temperature=0.07, k=k, include_positive=include_positive, **kw)
    assert out["loss"].item() == pytest.approx(expected_loss, rel=1e-5)
    assert out["n_negatives"].item() == pytest.approx(np.mean([len(s) for s in expected_sets]))


def test_mask_with_distinct_scenes_is_the_paper_pool():
    z1, z2, queue = _unit(5, 8, 14), _unit(5, 8, 15), _unit(7, 8, 16)
    plain = hard_negative_infonce(z1, z2, queue, k=6, include_positive=False)
    masked = hard_negative_infonce(z1, z2, queue, k=6, include_positive=False, groups=torch.arange(5),
                                   queue_groups=torch.arange(5, 12))
    assert masked["loss"].item() == pytest.approx(plain["loss"].item(), rel=1e-6)


def test_all_candidates_masked_gives_zero_loss():
    z1, z2 = _unit(4, 8, 17), _unit(4, 8, 18)
    out = hard_negative_infonce(z1, z2, None, k=3, groups=torch.zeros(4, dtype=torch.long))
    assert out["loss"].item() == pytest.approx(0.0, abs=1e-6) and out["n_negatives"].item() == 0


def test_queue_keeps_scene_ids_and_module_masks_same_scene():
    q = FeatureQueue(capacity=3, dim=2)
    q.enqueue(torch.zeros(2, 2), torch.tensor([4, 5]), torch.tensor([0, 1]))
    q.enqueue(torch.ones(2, 2))  # no ids: -1 (never masked)
    assert q.groups().tolist() == [5, -1, -1] and q.times().tolist() == [1, 0, 0]
    loss_fn = HardNegativeInfoNCE(dim=8, k=20, queue_size=16, include_positive=False,
                                  exclude_same_scene=True).train()
    z1, z2 = _unit(4, 8, 19), _unit(4, 8, 20)
    groups = torch.tensor([0, 0, 1, 1])
    assert loss_fn(z1, z2, groups=groups)["n_negatives"].item() == 4  # the other scene's two clips x 2 views
    assert loss_fn.queue.groups().tolist() == [0, 0, 1, 1]
    assert loss_fn(z1, z2, groups=groups)["n_negatives"].item() == 6  # + the queued other-scene rows
    literal = HardNegativeInfoNCE(dim=8, k=20, queue_size=0, include_positive=False).train()
    assert literal(z1, z2, groups=groups)["n_negatives"].item() == 6  # flag off: the paper's pool

"""Contrastive loss of the TFSF encoder: InfoNCE over the K hardest of in-batch + queue negatives.

Paper §3.2, Algorithm 1, eqs. 18-20. For anchor ``z_i^(1)`` the positive is ``z_i^(2)``; the negative pool
is the in-batch set ``{z_j^(k) : j != i or k = 2}`` (everything in the batch but the anchor itself; read
literally it contains the positive ``z_i^(2)``, which ``include_positive=False`` drops) together with the
FIFO queue ``Q`` of detached ``z^(2)`` from earlier steps. Only the K most similar candidates enter the
denominator::

    L_i = -log( exp(s_i+) / (exp(s_i+) + sum_{z in TopK_i} exp(z_i^(1) . z / tau)) ),   L = mean_i L_i

Gradients flow through every in-batch term; queue entries are constants.
"""

from __future__ import annotations

import torch
from torch import nn


class FeatureQueue:
    """FIFO memory queue of detached embeddings with a fixed capacity (Algorithm 1 line 20).

    Starts empty; ``enqueue`` appends the newest rows and drops the oldest beyond ``capacity``.

    Args:
        capacity: M_Q, the most rows kept (0 disables the queue).
        dim: embedding dimension m.
    """

    def __init__(self, capacity: int, dim: int):
        if capacity < 0:
            raise ValueError(f"capacity must be >= 0, got {capacity}")
        self.capacity = capacity
        self.dim = dim
        self._buf = torch.empty(0, dim)  # (|Q|, m), oldest first

    def __len__(self) -> int:
        return self._buf.shape[0]

    def tensor(self) -> torch.Tensor:
        """The queue's contents (|Q|, m), oldest first."""
        return self._buf

    def enqueue(self, z: torch.Tensor) -> None:
        """Append (n, m) rows (detached, copied); keep only the newest ``capacity`` rows."""
        if z.ndim != 2 or z.shape[1] != self.dim:
            raise ValueError(f"enqueue expects (n, {self.dim}), got {tuple(z.shape)}")
        if self.capacity == 0:
            return
        buf = self._buf.to(device=z.device, dtype=z.dtype)
        self._buf = torch.cat([buf, z.detach().clone()], dim=0)[-self.capacity:]


def negative_candidates(z1: torch.Tensor, z2: torch.Tensor, queue: torch.Tensor | None,
                        include_positive: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Similarities of every anchor to every negative candidate, and which candidates are allowed.

    Args:
        z1: anchors z^(1) (B, m), unit rows.
        z2: positives z^(2) (B, m), unit rows.
        queue: detached queue rows (Q, m) or None.
        include_positive: keep z_i^(2) among anchor i's candidates (the paper's literal set).

    Returns:
        sims (B, 2B + Q): z_i^(1) . [z^(1); z^(2); Q]; allowed (B, 2B + Q) bool: False for z_i^(1) itself
        (and for z_i^(2) when ``include_positive`` is False).
    """
    b = z1.shape[0]
    pool = [z1, z2] + ([queue.to(z1)] if queue is not None and len(queue) else [])
    cand = torch.cat(pool, dim=0)  # (2B + Q, m)
    sims = z1 @ cand.T  # (B, 2B + Q)
    allowed = torch.ones_like(sims, dtype=torch.bool)
    idx = torch.arange(b, device=z1.device)
    allowed[idx, idx] = False  # the anchor itself
    if not include_positive:
        allowed[idx, b + idx] = False
    return sims, allowed


def hard_negative_indices(sims: torch.Tensor, allowed: torch.Tensor, k: int) -> torch.Tensor:
    """Column indices of the K most similar allowed candidates per row (B, min(K, n_allowed)), best first."""
    n_allowed = int(allowed.sum(dim=1).min())
    k_eff = min(k, n_allowed)
    masked = sims.masked_fill(~allowed, float("-inf"))
    return masked.topk(k_eff, dim=1).indices


def hard_negative_infonce(z1: torch.Tensor, z2: torch.Tensor, queue: torch.Tensor | None = None, *,
                          temperature: float = 0.07, k: int = 10,
                          include_positive: bool = True) -> dict[str, torch.Tensor]:
    """Eq. 20 averaged over the batch.

    Args:
        z1: (B, m) L2-normalised anchors.
        z2: (B, m) L2-normalised positives (the other view of the same clips).
        queue: (Q, m) detached negatives, or None / empty.
        temperature: tau.
        k: K, hard negatives kept per anchor (fewer if fewer candidates exist).
        include_positive: see :func:`negative_candidates`.

    Returns:
        {"loss": scalar, "pos_sim": mean z_i^(1) . z_i^(2), "hard_neg_sim": mean similarity of the kept
        negatives, "n_negatives": number kept per anchor} (all detached except "loss").
    """
    if z1.shape != z2.shape or z1.ndim != 2:
        raise ValueError(f"z1 and z2 must both be (B, m), got {tuple(z1.shape)} and {tuple(z2.shape)}")
    sims, allowed = negative_candidates(z1, z2, queue, include_positive)
    idx = hard_negative_indices(sims, allowed, k)  # (B, K)
    neg = sims.gather(1, idx) / temperature  # (B, K)
    pos = (z1 * z2).sum(dim=1, keepdim=True) / temperature  # (B, 1), eq. 18
    logits = torch.cat([pos, neg], dim=1)  # (B, 1 + K)
    loss = (torch.logsumexp(logits, dim=1) - pos[:, 0]).mean()  # -log(e^pos / (e^pos + sum e^neg))
    return {
        "loss": loss,
        "pos_sim": (pos * temperature).mean().detach(),
        "hard_neg_sim": (neg * temperature).mean().detach(),
        "n_negatives": torch.tensor(float(idx.shape[1])),
    }


class HardNegativeInfoNCE(nn.Module):
    """Module form of :func:`hard_negative_infonce` holding its queue (Algorithm 1, lines 11-20).

    ``forward(z1, z2)`` computes the loss against the current queue and, in training mode, enqueues
    ``z2`` afterwards (the queue never contains the current batch).
    """

    def __init__(self, dim: int, temperature: float = 0.07, k: int = 10, queue_size: int = 1024,
                 include_positive: bool = True):
        super().__init__()
        self.temperature = temperature
        self.k = k
        self.include_positive = include_positive
        self.queue = FeatureQueue(queue_size, dim)

    def forward(self, z1: torch.Tensor, z2: torch.Tensor, use_queue: bool = True) -> dict[str, torch.Tensor]:
        out = hard_negative_infonce(z1, z2, self.queue.tensor() if use_queue else None,
                                    temperature=self.temperature, k=self.k, include_positive=self.include_positive)
        if self.training and use_queue:
            self.queue.enqueue(z2)
        return out

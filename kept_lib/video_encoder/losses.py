"""Contrastive loss of the TFSF encoder: InfoNCE over the K hardest of in-batch + queue negatives.

Paper §3.2, Algorithm 1, eqs. 18-20. For anchor ``z_i^(1)`` the positive is ``z_i^(2)``; the negative pool
is the in-batch set ``{z_j^(k) : j != i or k = 2}`` (everything in the batch but the anchor itself; read
literally it contains the positive ``z_i^(2)``, which ``include_positive=False`` drops) together with the
FIFO queue ``Q`` of detached ``z^(2)`` from earlier steps. Only the K most similar candidates enter the
denominator::

    L_i = -log( exp(s_i+) / (exp(s_i+) + sum_{z in TopK_i} exp(z_i^(1) . z / tau)) ),   L = mean_i L_i

Gradients flow through every in-batch term; queue entries are constants.

False-negative masking (a documented deviation, off = the paper's literal pool): on a small world of
overlapping stride-1 clips the K hardest candidates are the anchor's own temporal neighbours (6 of 7 frames
shared), i.e. false negatives. With ``groups`` (a scene id per row) and optionally ``times`` (keyframe index
of each clip's t0) given, a candidate of the anchor's scene is never a negative -- within ``window``
keyframes of the anchor, or anywhere in the scene when ``window`` is None. The queue then stores each
row's scene id and time next to its embedding. Rows may end up with fewer than K allowed candidates; the
missing slots are -inf logits (they add nothing to the denominator).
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
        self._groups = torch.empty(0, dtype=torch.long)  # (|Q|,) scene id per row (-1 = unknown)
        self._times = torch.empty(0, dtype=torch.long)  # (|Q|,) keyframe index of t0 per row

    def __len__(self) -> int:
        return self._buf.shape[0]

    def tensor(self) -> torch.Tensor:
        """The queue's contents (|Q|, m), oldest first."""
        return self._buf

    def groups(self) -> torch.Tensor:
        """Scene id of each stored row (|Q|,), aligned with :meth:`tensor` (-1 where none was given)."""
        return self._groups

    def times(self) -> torch.Tensor:
        """Keyframe index of each stored row's t0 (|Q|,), aligned with :meth:`tensor`."""
        return self._times

    def state_tensors(self) -> dict[str, torch.Tensor]:
        """The queue's contents as CPU tensors (for a resumable checkpoint): rows oldest first, so the write
        position is ``len(self)`` (the next rows are appended there, the oldest dropped beyond ``capacity``)."""
        return {"embeddings": self._buf.detach().cpu().contiguous(), "scene_ids": self._groups.contiguous(),
                "t0": self._times.contiguous()}

    def load_state_tensors(self, state: dict[str, torch.Tensor]) -> None:
        """Restore what :meth:`state_tensors` returned (validated against this queue's capacity and dim)."""
        buf, groups, times = state["embeddings"], state["scene_ids"], state["t0"]
        n = buf.shape[0]
        if buf.ndim != 2 or (n and buf.shape[1] != self.dim) or n > self.capacity or groups.shape != (n,) \
                or times.shape != (n,):
            raise ValueError(f"queue state {tuple(buf.shape)} does not fit capacity {self.capacity}, dim {self.dim}")
        self._buf = buf.clone().reshape(n, self.dim)
        self._groups = groups.long().clone()
        self._times = times.long().clone()

    def enqueue(self, z: torch.Tensor, groups: torch.Tensor | None = None, times: torch.Tensor | None = None
                ) -> None:
        """Append (n, m) rows (detached, copied) with their scene ids / times; keep the newest ``capacity``."""
        if z.ndim != 2 or z.shape[1] != self.dim:
            raise ValueError(f"enqueue expects (n, {self.dim}), got {tuple(z.shape)}")
        if self.capacity == 0:
            return
        n = z.shape[0]
        g = torch.full((n,), -1, dtype=torch.long) if groups is None else groups.detach().cpu().long().view(n)
        t = torch.zeros(n, dtype=torch.long) if times is None else times.detach().cpu().long().view(n)
        buf = self._buf.to(device=z.device, dtype=z.dtype)
        self._buf = torch.cat([buf, z.detach().clone()], dim=0)[-self.capacity:]
        self._groups = torch.cat([self._groups, g])[-self.capacity:]
        self._times = torch.cat([self._times, t])[-self.capacity:]


def negative_candidates(z1: torch.Tensor, z2: torch.Tensor, queue: torch.Tensor | None,
                        include_positive: bool = True, *, groups: torch.Tensor | None = None,
                        times: torch.Tensor | None = None, queue_groups: torch.Tensor | None = None,
                        queue_times: torch.Tensor | None = None, window: int | None = None
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Similarities of every anchor to every negative candidate, and which candidates are allowed.

    Args:
        z1: anchors z^(1) (B, m), unit rows.
        z2: positives z^(2) (B, m), unit rows.
        queue: detached queue rows (Q, m) or None.
        include_positive: keep z_i^(2) among anchor i's candidates (the paper's literal set).
        groups: (B,) scene id of each batch row; None = no false-negative masking (the paper).
        times: (B,) keyframe index of each row's t0 (needed when ``window`` is set).
        queue_groups, queue_times: (Q,) the same for the queue rows (-1 = unknown scene, never masked).
        window: with ``groups``, mask same-scene candidates with |t - t_i| <= window; None = the whole scene.

    Returns:
        sims (B, 2B + Q): z_i^(1) . [z^(1); z^(2); Q]; allowed (B, 2B + Q) bool: False for z_i^(1) itself
        (and for z_i^(2) when ``include_positive`` is False; with ``groups``, also for every candidate of
        the anchor's scene within the window -- z_i^(2) included, it is the same clip).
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
    if groups is not None:
        q = sims.shape[1] - 2 * b
        g = groups.to(device=z1.device, dtype=torch.long).view(b)
        t = (torch.zeros(b, dtype=torch.long, device=z1.device) if times is None
             else times.to(device=z1.device, dtype=torch.long).view(b))
        cg, ct = [g, g], [t, t]
        if q:
            cg.append(torch.full((q,), -1, dtype=torch.long, device=z1.device) if queue_groups is None
                      else queue_groups.to(device=z1.device, dtype=torch.long).view(q))
            ct.append(torch.zeros(q, dtype=torch.long, device=z1.device) if queue_times is None
                      else queue_times.to(device=z1.device, dtype=torch.long).view(q))
        cand_g, cand_t = torch.cat(cg), torch.cat(ct)  # (2B + Q,)
        same = (g[:, None] == cand_g[None]) & (cand_g[None] >= 0)  # (B, 2B + Q)
        if window is not None:
            same &= (t[:, None] - cand_t[None]).abs() <= window
        allowed &= ~same
    return sims, allowed


def hard_negative_indices(sims: torch.Tensor, allowed: torch.Tensor, k: int) -> torch.Tensor:
    """Column indices of the K most similar allowed candidates per row, best first.

    Shape (B, min(K, most allowed in any row)). Rows with fewer allowed candidates are padded with
    disallowed columns (``allowed.gather(1, idx)`` tells which slots are real).
    """
    n_allowed = int(allowed.sum(dim=1).max()) if allowed.numel() else 0
    k_eff = min(k, n_allowed)
    masked = sims.masked_fill(~allowed, float("-inf"))
    return masked.topk(k_eff, dim=1).indices


def hard_negative_infonce(z1: torch.Tensor, z2: torch.Tensor, queue: torch.Tensor | None = None, *,
                          temperature: float = 0.07, k: int = 10,
                          include_positive: bool = True, groups: torch.Tensor | None = None,
                          times: torch.Tensor | None = None, queue_groups: torch.Tensor | None = None,
                          queue_times: torch.Tensor | None = None,
                          window: int | None = None) -> dict[str, torch.Tensor]:
    """Eq. 20 averaged over the batch.

    Args:
        z1: (B, m) L2-normalised anchors.
        z2: (B, m) L2-normalised positives (the other view of the same clips).
        queue: (Q, m) detached negatives, or None / empty.
        temperature: tau.
        k: K, hard negatives kept per anchor (fewer if fewer candidates exist).
        include_positive, groups, times, queue_groups, queue_times, window: see :func:`negative_candidates`
            (``groups`` None = the paper's pool, no false-negative masking).

    Returns:
        {"loss": scalar, "pos_sim": mean z_i^(1) . z_i^(2), "hard_neg_sim": mean similarity of the kept
        negatives, "n_negatives": mean number kept per anchor} (all detached except "loss").
    """
    if z1.shape != z2.shape or z1.ndim != 2:
        raise ValueError(f"z1 and z2 must both be (B, m), got {tuple(z1.shape)} and {tuple(z2.shape)}")
    sims, allowed = negative_candidates(z1, z2, queue, include_positive, groups=groups, times=times,
                                        queue_groups=queue_groups, queue_times=queue_times, window=window)
    idx = hard_negative_indices(sims, allowed, k)  # (B, K)
    valid = allowed.gather(1, idx)  # (B, K): False = padding of a row with fewer than K candidates
    raw = sims.gather(1, idx)  # (B, K)
    neg = raw.masked_fill(~valid, float("-inf")) / temperature  # padded slots add exp(-inf) = 0
    pos = (z1 * z2).sum(dim=1, keepdim=True) / temperature  # (B, 1), eq. 18
    logits = torch.cat([pos, neg], dim=1)  # (B, 1 + K)
    loss = (torch.logsumexp(logits, dim=1) - pos[:, 0]).mean()  # -log(e^pos / (e^pos + sum e^neg))
    n_valid = valid.sum()
    hard = (raw * valid).sum() / n_valid if n_valid > 0 else torch.tensor(float("nan"))
    return {
        "loss": loss,
        "pos_sim": (pos * temperature).mean().detach(),
        "hard_neg_sim": hard.detach(),
        "n_negatives": valid.sum(dim=1).float().mean().detach(),
    }


class HardNegativeInfoNCE(nn.Module):
    """Module form of :func:`hard_negative_infonce` holding its queue (Algorithm 1, lines 11-20).

    ``forward(z1, z2, groups=, times=)`` computes the loss against the current queue and, in training mode,
    enqueues ``z2`` (with its scene ids and times) afterwards (the queue never contains the current batch).
    With ``exclude_same_scene`` the rows' ``groups`` switch on the false-negative mask (``window`` in
    keyframes, None = whole scene); without it, or without ``groups``, the pool is the paper's.
    """

    def __init__(self, dim: int, temperature: float = 0.07, k: int = 10, queue_size: int = 1024,
                 include_positive: bool = True, exclude_same_scene: bool = False, window: int | None = None):
        super().__init__()
        self.temperature = temperature
        self.k = k
        self.include_positive = include_positive
        self.exclude_same_scene = exclude_same_scene
        self.window = window
        self.queue = FeatureQueue(queue_size, dim)

    def forward(self, z1: torch.Tensor, z2: torch.Tensor, use_queue: bool = True, groups: torch.Tensor | None = None,
                times: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        mask = self.exclude_same_scene and groups is not None
        out = hard_negative_infonce(
            z1, z2, self.queue.tensor() if use_queue else None, temperature=self.temperature, k=self.k,
            include_positive=self.include_positive, groups=groups if mask else None, times=times,
            queue_groups=self.queue.groups() if use_queue else None,
            queue_times=self.queue.times() if use_queue else None, window=self.window)
        if self.training and use_queue:
            self.queue.enqueue(z2, groups, times)
        return out

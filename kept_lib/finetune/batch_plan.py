"""The micro-batch plan of a LoRA run: sample order, micro-batches per rank, optimizer steps, LR schedule.

A pure function of the data size and the config (and the rank / world size), so a run can be resumed
exactly and ``W`` data-parallel ranks train what one process trains (see ``kept_lib.finetune.train``).
"""

from __future__ import annotations

import math

import torch

from kept_lib.finetune.config import LoRAStageConfig
from kept_lib.training.lr_schedule import lr_scheduler


def epoch_order(n: int, seed: int, epoch: int) -> list[int]:
    """The shuffled sample order of one epoch: a pure function of (n, seed, epoch)."""
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(epoch))
    return torch.randperm(n, generator=g).tolist()


def _grad_accum_field(cfg: LoRAStageConfig) -> str:
    """``stage_b.grad_accum`` for a ``StageBConfig`` (the pipeline's section names), else ``grad_accum``."""
    name = type(cfg).__name__
    if len(name) == len("StageXConfig") and name.startswith("Stage") and name.endswith("Config"):
        return f"stage_{name[5].lower()}.grad_accum"
    return "grad_accum"


def grad_accum_per_rank(cfg: LoRAStageConfig, world: int, field: str | None = None) -> int:
    """Micro-batches each of ``world`` data-parallel ranks accumulates per optimizer step: ``grad_accum / world``.

    So the effective batch is ``per_device_batch_size x grad_accum`` on any number of ranks, and a
    ``world``-rank run trains what one process trains with the same config (the artifact key, which holds
    no world size, names one result).

    Args:
        cfg: the stage config.
        world: the number of data-parallel ranks (1 = one process).
        field: the config field to name in the error (default ``stage_x.grad_accum`` from the config class).

    Raises:
        ValueError: ``world`` does not divide ``grad_accum``; the message says which ranks counts would.
    """
    if world < 1:
        raise ValueError(f"the world size must be >= 1, got {world}")
    accum = cfg.grad_accum
    if accum % world == 0:
        return accum // world
    field = field or _grad_accum_field(cfg)
    fits = [d for d in range(2, accum + 1) if accum % d == 0]
    ranks = (", ".join(map(str, fits[:-1])) + f" or {fits[-1]}" if len(fits) > 1 else str(fits[0])) if fits else ""
    use = f"use {ranks} ranks (or one process)" if fits else "run it in one process"
    raise ValueError(
        f"{field}={accum} cannot be split over {world} data-parallel ranks: each rank accumulates "
        f"{field} / ranks micro-batches per optimizer step, so that a step trains the same "
        f"{cfg.per_device_batch_size} x {accum} samples as one process does (the artifact key holds no world "
        f"size). Either {use}, or set {field} to a multiple of {world} (this changes the effective batch, "
        "hence the training and the artifact key)"
    )


def micro_batch_plan(n: int, cfg: LoRAStageConfig, rank: int = 0, world: int = 1) -> list[tuple[int, list[int]]]:
    """Every micro-batch of the run for one rank, as ``(epoch, sample indices)``, in order.

    The single-process plan (``world == 1``): each epoch's permutation (``epoch_order``; fractional
    ``epochs`` keep the leading fraction of the last epoch's) cut into micro-batches of
    ``per_device_batch_size`` (the last of an epoch may be short), epochs chained; optimizer step ``s`` is
    micro-batches ``s*a .. s*a + a - 1`` (``a = grad_accum``; a step may span an epoch end, the last may be
    short).

    Rank ``r`` of ``world`` gets the single-process micro-batches ``r, r + world, r + 2*world, ...``: with
    ``a' = a / world`` (``grad_accum_per_rank``) per step, its window of step ``s`` is ``s*a + r + world*k``
    (``k < a'``), so the windows of all ranks together are exactly single-process step ``s`` -- the same
    micro-batches, hence the same samples, in every step (epoch ends and the last step included). Every
    rank gets ``steps x a'`` micro-batches; a rank left short in the last step gets empty ones (``[]``),
    which the loop runs with zero weight.

    Raises:
        ValueError: empty training set, a rank outside the world, or ``world`` not dividing ``grad_accum``.
    """
    if n < 1:
        raise ValueError("the training set is empty")
    if not 0 <= rank < world:
        raise ValueError(f"rank {rank} is outside a world of {world}")
    per_rank = grad_accum_per_rank(cfg, world)
    plan: list[tuple[int, list[int]]] = []
    full = math.ceil(cfg.epochs)
    bs = cfg.per_device_batch_size
    for e in range(full):
        order = epoch_order(n, cfg.seed, e)
        if e == full - 1 and cfg.epochs < full:
            order = order[: max(1, round(len(order) * (cfg.epochs - e)))]
        plan += [(e, order[i : i + bs]) for i in range(0, len(order), bs)]
    if world == 1:
        return plan
    steps = math.ceil(len(plan) / cfg.grad_accum)  # all of them: a max_steps cap stops the loop, not the plan
    mine = plan[rank::world]
    return mine + [(plan[-1][0], [])] * (steps * per_rank - len(mine))


def total_optimizer_steps(n_micro: int, cfg: LoRAStageConfig, world: int = 1) -> int:
    """Optimizer steps of a plan of ``n_micro`` micro-batches per rank (``micro_batch_plan(n, cfg, r, world)``).

    The same for every world size that divides ``grad_accum``: ``ceil(single-process micro-batches /
    grad_accum)``, capped by ``max_steps``.
    """
    steps = math.ceil(n_micro / grad_accum_per_rank(cfg, world))
    return min(steps, cfg.max_steps) if cfg.max_steps else steps


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: LoRAStageConfig, total_steps: int):
    """``cfg.scheduler`` over ``total_steps`` with ``ceil(warmup_ratio * total_steps)`` warm-up steps."""
    return lr_scheduler(optimizer, cfg.scheduler, math.ceil(cfg.warmup_ratio * total_steps), total_steps)


__all__ = ["build_scheduler", "epoch_order", "grad_accum_per_rank", "micro_batch_plan", "total_optimizer_steps"]

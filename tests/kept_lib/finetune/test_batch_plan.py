"""The data-parallel plan: W ranks take, step for step, the micro-batches one process takes.

``micro_batch_plan(n, cfg)`` is the single-process plan (each epoch's permutation cut into micro-batches of
``b = per_device_batch_size``, epochs chained; optimizer step ``s`` = micro-batches ``s*a .. s*a + a - 1``,
``a = grad_accum``). Rank ``r`` of ``W`` takes its micro-batches ``r, r + W, ...`` and accumulates ``a / W``
of them per step, so the ranks' windows of step ``s`` are together exactly single-process step ``s``: the
same micro-batches (same samples, same grouping, same order inside each), at uneven epoch ends (a short last
micro-batch, a step that spans two epochs, a fractional last epoch), in the short last step (where ranks
left without a micro-batch get empty ones) and under ``max_steps``. Where it does not hold: nowhere in the
sample sets; the gradients agree to float precision, not bitwise (DDP sums the ranks' gradients in another
order than one process's accumulation does).

Why not per-epoch round-robin over samples (rank ``r``'s micro-batch ``j`` of an epoch = permutation
positions ``r + W*(j*b + i)``, each epoch padded to the same length on every rank): it gives the same sets
only when every epoch but the last has a multiple of ``W`` micro-batches. For example n=11, b=1, a=2, W=2,
2 epochs: one process takes 22 micro-batches = 11 steps, and its step 6 is {epoch 0 position 10, epoch 1
position 0}; the per-epoch shards give each rank 6 + 6 micro-batches = 12 steps (another LR schedule), and
step 6 is {epoch 0 position 10} plus a padding micro-batch. The plan here is round-robin over the
single-process micro-batches of the whole run instead, which for b=1 inside the first epoch is that formula.
"""

from __future__ import annotations

import math
from collections import Counter
from types import SimpleNamespace

import pytest
import torch
from _finetune_helpers import PAD, ToySFT, tiny_qwen2vl

from kept_lib.finetune.config import LoRAStageConfig, StageBConfig, StageCConfig
from kept_lib.finetune.lora import apply_trainable
from kept_lib.finetune.batch_plan import build_scheduler, grad_accum_per_rank, micro_batch_plan, total_optimizer_steps
from kept_lib.finetune.train import train_lora

# (n, per_device_batch_size, grad_accum, epochs, max_steps): uneven epoch ends on purpose
CASES = [
    (11, 1, 4, 2.0, 0),  # 11 micro-batches per epoch: step 3 spans epochs 0 and 1; last step short
    (11, 1, 2, 2.0, 0),  # the counterexample of the module docstring (W = 2)
    (13, 3, 4, 1.5, 0),  # a 1-sample micro-batch ends epoch 0 (13 = 4x3 + 1); half an epoch: round(6.5) = 6
    (10, 2, 8, 3.0, 0),  # 5 micro-batches per epoch, 8 per step: every step spans an epoch end
    (7, 1, 4, 1.0, 0),  # one epoch, last step 3 of 4 micro-batches
    (5, 2, 4, 2.5, 0),  # 3 + 3 + 1 micro-batches: short ones end epochs 0 and 1, then round(2.5) = 2 samples
    (1, 1, 4, 3.0, 0),  # fewer micro-batches than one step: W=4 leaves three ranks with padding only
    (17, 4, 4, 2.0, 3),  # max_steps cuts the run inside epoch 1
    (9, 2, 4, 0.4, 0),  # less than one epoch (4 of 9 samples)
]


def _steps(plan: list[tuple[int, list[int]]], per_step: int, total: int) -> list[list[tuple[int, list[int]]]]:
    return [plan[s * per_step:(s + 1) * per_step] for s in range(total)]


def _samples(window) -> Counter:
    return Counter((e, i) for e, b in window for i in b)


@pytest.mark.parametrize("world,n,bs,accum,epochs,max_steps",
                         [(w, *c) for c in CASES for w in (1, 2, 4) if c[2] % w == 0])  # else refused: below
def test_each_step_of_w_ranks_trains_the_micro_batches_of_that_step_in_one_process(
        world, n, bs, accum, epochs, max_steps):
    cfg = StageBConfig(epochs=epochs, per_device_batch_size=bs, grad_accum=accum, max_steps=max_steps, seed=5)
    single = micro_batch_plan(n, cfg)
    total = total_optimizer_steps(len(single), cfg)
    per_rank = grad_accum_per_rank(cfg, world)
    assert per_rank * world == accum
    plans = [micro_batch_plan(n, cfg, r, world) for r in range(world)]
    uncapped = math.ceil(len(single) / accum)
    for p in plans:  # every rank runs the same number of micro-batches: no rank waits in a collective alone
        assert len(p) == (uncapped * per_rank if world > 1 else len(single))
        assert total_optimizer_steps(len(p), cfg, world) == total  # same schedule length, warm-up included
    one = _steps(single, accum, total)
    ranks = [_steps(p, per_rank, total) for p in plans]
    for s in range(total):
        # the same micro-batches (grouping and order inside each included), hence the same samples
        union = sorted((e, b) for r in range(world) for e, b in ranks[r][s] if b)
        assert union == sorted(one[s]), s
        assert sum((_samples(ranks[r][s]) for r in range(world)), Counter()) == _samples(one[s]), s
        assert all(len(b) <= bs for r in range(world) for _, b in ranks[r][s])
        padding = sum(1 for r in range(world) for _, b in ranks[r][s] if not b)
        # only the short last step pads (every other 1-process step is full); one process never pads
        assert padding == (accum - len(one[s]) if world > 1 else 0) and (padding == 0 or s == total - 1)
    # disjoint shards: over the whole run no sample of an epoch is on two ranks, and each epoch is complete
    for e in sorted({ep for ep, _ in single}):
        seen = [i for p in plans for ep, b in p if ep == e for i in b]
        assert Counter(seen) == Counter(i for ep, b in single if ep == e for i in b)


def test_the_cases_cover_uneven_epoch_ends():
    """The cases above are the hard ones: steps spanning epochs, short micro-batches, short last steps."""
    spans = shorts = short_last = 0
    for n, bs, accum, epochs, max_steps in CASES:
        cfg = StageBConfig(epochs=epochs, per_device_batch_size=bs, grad_accum=accum, max_steps=max_steps, seed=5)
        single = micro_batch_plan(n, cfg)
        steps = _steps(single, accum, total_optimizer_steps(len(single), cfg))
        spans += any(len({e for e, _ in w}) > 1 for w in steps)
        shorts += any(0 < len(b) < bs for _, b in single)
        short_last += len(steps[-1]) < accum
    assert spans >= 3 and shorts >= 2 and short_last >= 4


def test_w_ranks_take_the_single_process_steps_where_per_epoch_shards_would_not():
    """The docstring's example, on the plan itself: 11 steps, and step 6 spans the epoch end over the ranks."""
    cfg = StageBConfig(epochs=2, per_device_batch_size=1, grad_accum=2, seed=5)
    single = micro_batch_plan(11, cfg)
    plans = [micro_batch_plan(11, cfg, r, 2) for r in range(2)]
    assert total_optimizer_steps(len(single), cfg) == total_optimizer_steps(len(plans[0]), cfg, 2) == 11
    assert [plans[0][5], plans[1][5]] == single[10:12] and [e for e, _ in single[10:12]] == [0, 1]
    assert all(b for p in plans for _, b in p)  # 22 micro-batches, 2 per step: no padding (per-epoch shards: 2)


def test_one_process_plan_is_unchanged_by_the_world_argument():
    cfg = StageCConfig(epochs=1.5, per_device_batch_size=3, grad_accum=4, seed=2)
    assert micro_batch_plan(13, cfg, 0, 1) == micro_batch_plan(13, cfg)
    assert [len(b) for _, b in micro_batch_plan(13, cfg)] == [3, 3, 3, 3, 1, 3, 3]  # 13 = 4x3 + 1; round(6.5) = 6


# ------------------------------------------------------------------------------------ grad_accum % world


@pytest.mark.parametrize("accum,world,fits", [(8, 3, "use 2, 4 or 8 ranks"), (6, 4, "use 2, 3 or 6 ranks"),
                                              (1, 2, "run it in one process"), (3, 2, "use 3 ranks")])
def test_a_world_that_does_not_divide_grad_accum_is_refused_with_the_fix(accum, world, fits):
    cfg = StageCConfig(grad_accum=accum)
    expected = f"stage_c.grad_accum={accum} cannot be split over {world} data-parallel ranks"
    for call in (lambda: grad_accum_per_rank(cfg, world), lambda: micro_batch_plan(20, cfg, 0, world),
                 lambda: total_optimizer_steps(20, cfg, world)):
        with pytest.raises(ValueError) as info:
            call()
        msg = str(info.value)
        assert msg.startswith(expected) and fits in msg
        assert f"set stage_c.grad_accum to a multiple of {world}" in msg and "artifact key" in msg
    assert grad_accum_per_rank(StageCConfig(grad_accum=8), 4) == 2
    with pytest.raises(ValueError, match=r"^grad_accum=3 cannot"):  # a config class of no pipeline section
        grad_accum_per_rank(LoRAStageConfig(grad_accum=3), 2)


def test_train_lora_refuses_the_world_before_training(tmp_path):
    """Three ranks and grad_accum 2: the error comes before the model moves or a checkpoint folder appears."""
    cfg = StageBConfig(epochs=1, per_device_batch_size=1, grad_accum=2, seed=1)
    model = apply_trainable(tiny_qwen2vl(), cfg)
    before = {n: p.detach().clone() for n, p in model.named_parameters() if p.requires_grad}
    accelerator = SimpleNamespace(device=torch.device("cpu"), process_index=0, num_processes=3)  # rank 0 of 3
    with pytest.raises(ValueError, match=r"stage_b\.grad_accum=2 cannot be split over 3 .* use 2 ranks"):
        train_lora(model, ToySFT(6), None, cfg, pad_token_id=PAD, checkpoint_dir=tmp_path / "ck",
                   accelerator=accelerator)
    assert not (tmp_path / "ck").exists()
    for n, p in model.named_parameters():
        if p.requires_grad:
            assert torch.equal(p.detach(), before[n])


# ------------------------------------------------------------------------------------------- dropout


def _trained(cfg, tmp_path, name, global_seed):
    torch.manual_seed(0)
    model = apply_trainable(tiny_qwen2vl(), cfg)  # same init: LoRA init is seeded by the config
    torch.manual_seed(global_seed)  # what a rank's global generator holds when training starts
    train_lora(model, ToySFT(8, seed=1), None, cfg, pad_token_id=PAD, checkpoint_dir=tmp_path / name)
    return {n: p.detach().clone() for n, p in model.named_parameters() if p.requires_grad}


def test_dropout_masks_come_from_the_micro_batch_not_from_the_global_generator(tmp_path):
    """So a rank that trains micro-batch g draws the mask one process draws for g (lora_dropout > 0)."""
    cfg = StageCConfig(epochs=1, lr=1e-2, per_device_batch_size=2, grad_accum=2, lora_dropout=0.3, seed=3,
                       checkpoint_every_steps=0)
    a = _trained(cfg, tmp_path, "a", global_seed=1)
    b = _trained(cfg, tmp_path, "b", global_seed=12345)
    for n in a:
        assert torch.equal(a[n], b[n]), n
    no_dropout = _trained(cfg.model_copy(update={"lora_dropout": 0.0}), tmp_path, "c", global_seed=1)
    assert any(not torch.allclose(a[n], no_dropout[n]) for n in a)  # the dropout did act


# ------------------------------------------------------------------------------- one process: plan, schedule


def _cfg(**kw):
    base = dict(epochs=2, lr=5e-3, per_device_batch_size=2, grad_accum=2, checkpoint_every_steps=2, seed=3)
    base.update(kw)
    return StageCConfig(**base)


def test_micro_batch_plan_rejects_a_rank_outside_the_world():
    with pytest.raises(ValueError, match="outside"):
        micro_batch_plan(4, StageBConfig(), rank=2, world=2)


def test_plan_covers_each_epoch_once_and_splits_ranks():
    cfg = _cfg(epochs=2, per_device_batch_size=3)
    plan = micro_batch_plan(10, cfg)
    for e in range(2):
        idx = [i for ep, b in plan if ep == e for i in b]
        assert sorted(idx) == list(range(10))
    assert plan == micro_batch_plan(10, cfg)  # deterministic
    r0 = [i for _, b in micro_batch_plan(10, cfg, 0, 2) if _ == 0 for i in b]
    r1 = [i for _, b in micro_batch_plan(10, cfg, 1, 2) if _ == 0 for i in b]
    assert not set(r0) & set(r1) and sorted(r0 + r1) == list(range(10))
    half = micro_batch_plan(10, _cfg(epochs=0.5, per_device_batch_size=1))
    assert len(half) == 5


def test_schedule_warms_up_then_cosine_decays():
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.AdamW([p], lr=1e-4)
    sched = build_scheduler(opt, StageCConfig(), total_steps=20)
    lrs = []
    for _ in range(20):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == 0.0 and math.isclose(lrs[2], 1e-4)  # ceil(0.1 * 20) = 2 warm-up steps
    assert all(a >= b for a, b in zip(lrs[2:], lrs[3:])) and lrs[-1] < 1e-5

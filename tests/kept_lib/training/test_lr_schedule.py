"""The one learning-rate schedule both training loops share (kept_lib.training.lr_schedule): transformers'."""

from __future__ import annotations

import math

import pytest
import torch

from kept_lib.training.lr_schedule import lr_scheduler


def _lrs(schedule, warmup, total, base=1.0):
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.AdamW([p], lr=base)
    sched = lr_scheduler(opt, schedule, warmup, total)
    out = []
    for _ in range(total):
        out.append(opt.param_groups[0]["lr"])  # the rate optimizer step s trains at
        opt.step()
        sched.step()
    return out


def test_schedule_warms_up_linearly_then_decays():
    assert _lrs("constant", 2, 6) == [0.0, 0.5, 1.0, 1.0, 1.0, 1.0]
    cos = _lrs("cosine", 2, 10)
    assert cos[:3] == [0.0, 0.5, 1.0]  # the peak right after the warm-up
    assert all(a > b for a, b in zip(cos[2:], cos[3:]))  # then strictly falling, a half cosine
    assert cos[6] == pytest.approx(0.5)  # half way through the 8 decay steps
    assert cos[-1] == pytest.approx(0.5 * (1 + math.cos(math.pi * 7 / 8)))
    assert _lrs("cosine", 0, 4) == pytest.approx([0.5 * (1 + math.cos(math.pi * s / 4)) for s in range(4)])
    assert _lrs("linear", 0, 4) == pytest.approx([1.0, 0.75, 0.5, 0.25])
    with pytest.raises(ValueError, match="schedule"):
        _lrs("step", 0, 4)

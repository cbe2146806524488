"""The answer-token loss: only supervised positions count."""

from __future__ import annotations

import math

import torch

from kept_lib.finetune.batches import IGNORE_INDEX
from kept_lib.finetune.loss import answer_token_loss


def test_answer_token_loss_counts_only_supervised_tokens():
    logits = torch.zeros(1, 5, 10)
    labels = torch.tensor([[IGNORE_INDEX, IGNORE_INDEX, 4, 7, IGNORE_INDEX]])
    loss, n = answer_token_loss(logits, labels)
    assert n == 2
    assert math.isclose(float(loss), 2 * math.log(10), rel_tol=1e-6)  # uniform logits

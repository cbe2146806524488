"""The answer-token loss: only supervised positions count."""

from __future__ import annotations

import math

import pytest
import torch

from kept_lib.finetune.batches import IGNORE_INDEX
from kept_lib.finetune.loss import NumberTargets, answer_token_loss


def test_answer_token_loss_counts_only_supervised_tokens():
    logits = torch.zeros(1, 5, 10)
    labels = torch.tensor([[IGNORE_INDEX, IGNORE_INDEX, 4, 7, IGNORE_INDEX]])
    loss, n = answer_token_loss(logits, labels)
    assert n == 2
    assert math.isclose(float(loss), 2 * math.log(10), rel_tol=1e-6)  # uniform logits


# ------------------------------------------------------------------ value-smoothed number targets (HL-Gauss)


def _targets(sigma: float) -> NumberTargets:
    # tokens 3..7 spell 1.0, 1.1, 1.2, 1.3, 1.4; token 2 ends in a colon (a JSON value follows); 0, 1, 8, 9 are text
    return NumberTargets(torch.arange(3, 8), torch.tensor([1.0, 1.1, 1.2, 1.3, 1.4], dtype=torch.float64), sigma,
                         torch.tensor([2]))


def _random_case(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(2, 6, 10, generator=g)
    # values: 5 and 3 in row 0, 4 in row 1 (each after token 2); 7 and 6 follow a number, as a key would
    labels = torch.tensor([[IGNORE_INDEX, 2, 5, 2, 3, 7], [IGNORE_INDEX, IGNORE_INDEX, 9, 2, 4, 6]])
    return logits, labels


def test_target_rows_sum_to_one_peak_at_the_label_and_centre_on_its_value():
    t = _targets(0.1)
    rows = t.target_rows(torch.tensor([5, 3, 7]))  # values 1.2, 1.0, 1.4
    torch.testing.assert_close(rows.sum(dim=1), torch.ones(3, dtype=torch.float64))
    assert rows.argmax(dim=1).tolist() == [2, 0, 4]
    assert math.isclose(float((rows[0] * t.values).sum()), 1.2, abs_tol=1e-12)  # symmetric neighbours
    assert rows[0, 1] > rows[0, 0] > 0  # nearer values get more of the target


def test_narrow_targets_give_the_one_hot_loss_and_no_value_leaves_it_unchanged():
    logits, labels = _random_case()
    one_hot, n = answer_token_loss(logits, labels)
    narrow, n2 = answer_token_loss(logits, labels, _targets(1e-4))
    assert n == n2 == 9
    torch.testing.assert_close(narrow, one_hot, rtol=1e-6, atol=1e-6)
    no_numbers = labels.masked_fill((labels >= 3) & (labels <= 7), 1)
    torch.testing.assert_close(answer_token_loss(logits, no_numbers, _targets(0.2))[0],
                               answer_token_loss(logits, no_numbers)[0], rtol=1e-6, atol=1e-6)
    # numbers that follow no colon (keys such as the horizon "1.0 seconds") keep their one-hot target
    keys_only = labels.masked_fill(labels == 2, 0)
    torch.testing.assert_close(answer_token_loss(logits, keys_only, _targets(0.2))[0],
                               answer_token_loss(logits, keys_only)[0], rtol=1e-6, atol=1e-6)


def test_smoothed_loss_is_the_cross_entropy_against_the_gaussian_target():
    # the naive computation: every supervised position's full target vector, dense
    logits, labels = _random_case(1)
    t = _targets(0.15)
    got, _ = answer_token_loss(logits, labels, t)
    want, smoothed = 0.0, 0
    for b in range(labels.shape[0]):
        for pos in range(1, labels.shape[1]):
            y, before = int(labels[b, pos]), int(labels[b, pos - 1])
            if y == IGNORE_INDEX:
                continue
            log_p = torch.log_softmax(logits[b, pos - 1].double(), dim=-1)
            q = torch.zeros(10, dtype=torch.float64)
            if 3 <= y <= 7 and before == 2:
                w = torch.exp(-0.5 * ((t.values - t.values[y - 3]) / t.sigma) ** 2)
                q[3:8] = w / w.sum()
                smoothed += 1
            else:
                q[y] = 1.0
            want += float(-(q * log_p).sum())
    assert smoothed == 3
    assert math.isclose(float(got), want, rel_tol=1e-5)


def test_smoothed_loss_is_least_where_the_model_gives_the_target():
    # the value's position: the loss's gradient vanishes at logits = log(target), and the loss is larger at
    # the one-hot optimum (all mass on the label) than there
    t = _targets(0.1)
    labels = torch.tensor([[IGNORE_INDEX, 2, 5]])
    q = torch.full((10,), 1e-12, dtype=torch.float64)
    q[3:8] = t.target_rows(torch.tensor([5]))[0]
    at_target = torch.log(q).float().reshape(1, 1, 10).repeat(1, 3, 1).requires_grad_(True)
    loss, _ = answer_token_loss(at_target, labels, t)
    loss.backward()
    assert float(at_target.grad[0, 1].abs().max()) < 1e-5  # the logits that predict the value
    assert float(at_target.grad[0, 0].abs().max()) > 0.1  # those that predict token 2: one-hot, far off
    peaked = at_target.detach().clone()
    peaked[0, 1] = -30.0
    peaked[0, 1, 5] = 0.0
    assert float(answer_token_loss(peaked, labels, t)[0]) > float(loss.detach()) + 0.1


def test_number_targets_of_the_tiny_tokenizer():
    from kept_lib.vlm.prompts import prompt_corpus
    from kept_lib.vlm.tokenizer import build_tiny_tokenizer, token_strings

    tok = build_tiny_tokenizer(prompt_corpus(0), vocab_size=2048)  # the tiny backbone's vocabulary
    t = NumberTargets.of_tokenizer(tok, 0.5)
    strings = token_strings(tok)
    assert len(t.token_ids) > 500 and bool((t.token_ids[1:] > t.token_ids[:-1]).all())
    for i, v in zip(t.token_ids.tolist()[:50], t.values.tolist()[:50]):
        assert float(strings[i]) == v
    assert bool((t.values < 0).any()) and bool((t.values > 10).any())  # past positions and distances ahead
    # in a contract answer the x / y / velocity values are smoothed, the horizon keys are not
    answer = '{"0.5 seconds": {"x": 3.0, "y": -0.2, "velocity": 24.5}, "1.0 seconds": {"x": 12.3, "y": 2.4, "velocity": 24.5}}'
    ids = torch.tensor(tok(answer)["input_ids"])
    values = t.is_value(ids[1:], ids[:-1])
    assert [strings[i] for i in ids[1:][values].tolist()] == ["3.0", "-0.2", "24.5", "12.3", "2.4", "24.5"]
    with pytest.raises(ValueError, match="sigma > 0"):
        NumberTargets.of_tokenizer(tok, 0.0)

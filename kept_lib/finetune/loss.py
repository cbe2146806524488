"""The answer-token loss: summed next-token cross-entropy on supervised positions, and its validation mean.

A number of the contract (``12.3``) is one token of the vocabulary, and one-hot cross-entropy counts
``12.4`` as wrong as ``50.0`` when the answer is ``12.3``: nothing in the loss says the tokens are ordered.
``NumberTargets`` (our option, off by default and in the paper) replaces the one-hot target at a position
whose label is a whole-number token written as a JSON value (right after a token that ends in ``:``, as
``"x": 12.3``; not a key such as the horizon ``"1.0 seconds"``, which must be exact) by a Gaussian over the
vocabulary's whole-number tokens by value, centred on the label's value (the "HL-Gauss" targets of Imani &
White 2018, Farebrother et al. 2024): a model trained on it puts its mass on values near the answer, which is
what the ``mean`` / ``median`` number choice of the constrained decoder reads. The validation loss stays the one-hot cross-entropy, the
log-likelihood of the true answer, so that runs with and without it are compared on one scale.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from kept_lib.finetune.batches import IGNORE_INDEX, SFTDataset, collate, model_inputs, to_device


#: A whole number as the contract writes it: an optional minus, digits, one decimal (``-12.3``).
WHOLE_NUMBER = re.compile(r"-?[0-9]+\.[0-9]")
#: A token after which a JSON value starts: it ends in a colon, perhaps with spaces (``', "y": '``).
BEFORE_VALUE = re.compile(r".*: *", re.DOTALL)


@dataclass(frozen=True)
class NumberTargets:
    """The whole-number tokens of a vocabulary, their values, and the width of the value-smoothed targets.

    Attributes:
        token_ids: (N,) long, the ids of the tokens that spell one whole number (``WHOLE_NUMBER``).
        values: (N,) float64, their values.
        sigma: std of the Gaussian target over ``values`` (the contract's units: m, km/h), > 0.
        before_value_ids: (K,) long, the tokens after which a number is a JSON value (``BEFORE_VALUE``): only
            there is its target smoothed.
    """

    token_ids: torch.Tensor
    values: torch.Tensor
    sigma: float
    before_value_ids: torch.Tensor

    @classmethod
    def of_tokenizer(cls, tokenizer, sigma: float) -> NumberTargets:
        """The whole-number tokens of ``tokenizer`` (decoded by ``token_strings``) with targets of std ``sigma``.

        Raises:
            ValueError: ``sigma`` is not positive, or the vocabulary has no whole-number token.
        """
        from kept_lib.vlm.tokenizer import token_strings

        if not sigma > 0:
            raise ValueError(f"the value-smoothed targets need sigma > 0, got {sigma}")
        strings = token_strings(tokenizer)
        pairs = [(i, float(s)) for i, s in enumerate(strings) if s and WHOLE_NUMBER.fullmatch(s)]
        if not pairs:
            raise ValueError("the vocabulary has no whole-number token (e.g. '12.3') to smooth the targets over")
        before = [i for i, s in enumerate(strings) if s and BEFORE_VALUE.fullmatch(s)]
        return cls(torch.tensor([i for i, _ in pairs], dtype=torch.long),
                   torch.tensor([v for _, v in pairs], dtype=torch.float64), float(sigma),
                   torch.tensor(before, dtype=torch.long))

    def target_rows(self, label_ids: torch.Tensor) -> torch.Tensor:
        """(n, N) the Gaussian targets over ``token_ids`` of labels ``label_ids`` (n,), all whole numbers.

        Each row sums to 1 and peaks at the label's own token.
        """
        index = torch.searchsorted(self.token_ids, label_ids.cpu())  # token_ids ascend by construction
        centre = self.values[index]  # (n,)
        z = (self.values[None, :] - centre[:, None]) / self.sigma  # (n, N)
        return torch.softmax(-0.5 * z * z, dim=1)

    def is_value(self, label_ids: torch.Tensor, previous_ids: torch.Tensor) -> torch.Tensor:
        """(…) bool: which of ``label_ids`` are whole-number tokens written as a JSON value, i.e. right after a
        ``before_value_ids`` token (``previous_ids``, the same shape: the token before each label)."""
        return (torch.isin(label_ids, self.token_ids.to(label_ids.device))
                & torch.isin(previous_ids, self.before_value_ids.to(previous_ids.device)))


def answer_token_loss(logits: torch.Tensor, labels: torch.Tensor,
                      number_targets: NumberTargets | None = None) -> tuple[torch.Tensor, int]:
    """Summed next-token cross-entropy over supervised positions.

    Args:
        logits: (B, L, V) model output.
        labels: (B, L) with ``-100`` on masked positions (labels[t] is the token at t).
        number_targets: None: one-hot targets everywhere (the paper). Else a supervised position whose label
            is a whole-number token written as a JSON value (after a token ending in ``:``; its previous label,
            so the answer's first token never is one) gets ``number_targets``' Gaussian target over the
            whole-number tokens instead, ``-sum_j q_j log p_j`` (the log-probabilities over the whole vocabulary,
            so the mass the model gives any other token is still paid for); every other position keeps its
            one-hot term.

    Returns:
        (sum of token losses as a scalar tensor, number of supervised tokens).
    """
    shift_logits = logits[:, :-1, :].float()
    shift_labels = labels[:, 1:].to(shift_logits.device)
    n = int((shift_labels != IGNORE_INDEX).sum())
    flat_logits = shift_logits.reshape(-1, shift_logits.shape[-1])  # (B*(L-1), V)
    flat_labels = shift_labels.reshape(-1)  # (B*(L-1),)
    if number_targets is None:
        loss = nn.functional.cross_entropy(flat_logits, flat_labels, ignore_index=IGNORE_INDEX, reduction="sum")
        return loss, n
    previous = labels[:, :-1].to(shift_logits.device).reshape(-1)  # (B*(L-1),) the token before each label
    number = number_targets.is_value(flat_labels, previous)  # (B*(L-1),) bool; IGNORE_INDEX is no token
    one_hot_labels = flat_labels.masked_fill(number, IGNORE_INDEX)
    loss = nn.functional.cross_entropy(flat_logits, one_hot_labels, ignore_index=IGNORE_INDEX, reduction="sum")
    if bool(number.any()):
        log_p = torch.log_softmax(flat_logits[number], dim=-1)  # (m, V)
        ids = number_targets.token_ids.to(log_p.device)
        q = number_targets.target_rows(flat_labels[number]).to(log_p)  # (m, N)
        loss = loss - (q * log_p[:, ids]).sum()
    return loss, n


@torch.no_grad()
def evaluate_loss(
    model: nn.Module,
    dataset: SFTDataset | None,
    pad_token_id: int,
    batch_size: int,
    device: torch.device,
    dtype: torch.dtype,
    accelerator: Any = None,
) -> float:
    """Token-weighted mean answer cross-entropy over ``dataset`` (NaN when empty)."""
    if dataset is None or len(dataset) == 0:
        return float("nan")
    rank, world = (accelerator.process_index, accelerator.num_processes) if accelerator else (0, 1)
    # Under DDP pass the unwrapped model: ranks may run different numbers of batches here, and a DDP
    # forward can itself be a collective (buffer broadcast).
    was_training = model.training
    model.eval()
    total = torch.zeros(2, dtype=torch.float64, device=device)
    idx = list(range(len(dataset)))[rank::world]
    for i in range(0, len(idx), batch_size):
        batch = to_device(collate([dataset[j] for j in idx[i : i + batch_size]], pad_token_id), device, dtype)
        logits = model(**model_inputs(batch)).logits
        loss, n = answer_token_loss(logits, batch["labels"])
        total += torch.tensor([float(loss), n], dtype=torch.float64, device=device)
    if accelerator is not None and world > 1:
        total = accelerator.reduce(total, reduction="sum")
    model.train(was_training)
    return float(total[0] / total[1]) if total[1] > 0 else float("nan")


__all__ = ["NumberTargets", "WHOLE_NUMBER", "answer_token_loss", "evaluate_loss"]

"""Constrained decoding: every generation is a valid instance of the output contract.

The contract's canonical spelling (``kept_lib.vlm.contract.format_trajectory``) is a regular language::

    {"0.5 seconds": {"x": N, "y": N, "velocity": U}, "1.0 seconds": {...}, ..., "3.0 seconds": {...}}

with N = ``-?(0|[1-9][0-9]{0,2})\\.[0-9]`` bounded to |N| <= ``max_abs_position_m`` (default 180.0 m, 3 s at
60 m/s) and U the same without the sign, bounded to ``max_velocity_kmh`` (default 216.0 km/h); the bounds
are ``PredictConfig.bounds`` (``ValueBounds``). ``TrajectoryGrammar`` compiles
it into a character automaton whose states are numbered in reading order (every transition goes forward,
so the automaton is a DAG). ``ConstraintTables`` runs every token string of a vocabulary through the
automaton once per state and keeps, per state, the allowed token ids, the state each leads to, and the
fewest tokens still needed to finish (a shortest path over the DAG). The logits processor then only
looks up tables: it masks disallowed tokens, and once the remaining budget gets tight it also masks tokens
after which the contract could not be finished within ``max_new_tokens``; in the final state only the
end token (``<|im_end|>``) is allowed. The tables depend only on the tokenizer and are cached per
tokenizer; building them for Qwen2's 151k-token vocabulary takes about a second.

Choosing each number (``number_choice``). ``"token"`` leaves the choice to ``generate()`` (greedy: the most
likely allowed token, the paper's decoding). ``"median"`` and ``"mean"`` are our own variants: where a number
starts, the processor reads the model's distribution over the tokens that spell one whole in-range number
(``12.3``), renormalised over them, and forces one of them: the median value (the smallest whose cumulative
probability reaches 0.5), or the one nearest to the mean. The median is the best point estimate of a
distribution under absolute error and the mean under squared error (minimum Bayes risk decoding of numbers;
Lukasik et al., "Regression-aware inference with LLMs", 2024), where the most likely token is neither: a
model that spreads its mass over 9.8, 10.1 and 12.4 m gets its middle, not its mode. Every later token is
conditioned on the numbers chosen, so the answer stays one trajectory. The mean is pulled by the small
probabilities a poorly calibrated model leaves on every far value, the median is not; which one wins
depends on the model (docs/vlm.md has both measured).
Both need a vocabulary in which numbers are single tokens (the tiny tokenizer's ``numbers`` split); one that
cuts them into pieces (Qwen2's digits, ``number_parts``) is refused. Multi-token spellings are left out.
A vocabulary that spells the minus sign apart (``sign_apart``: ``-`` then ``29.7``) gets the sign first, as
the more likely of "a minus" and "a whole non-negative number" where the number starts, then the magnitude by
the rule over the whole unsigned numbers that may follow the sign.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import get_args

from transformers import LogitsProcessor

from kept_lib.vlm.config import PredictConfig, ValueBounds
from kept_lib.vlm.contract import HORIZON_KEYS, MAX_ABS_VALUE

_DIGITS = "0123456789"
#: How each number of the contract is chosen (``TrajectoryJSONLogitsProcessor(number_choice=)``): the values
#: of ``PredictConfig.number_choice``, read from its type so that the two cannot drift apart.
NUMBER_CHOICES: tuple[str, ...] = get_args(PredictConfig.model_fields["number_choice"].annotation)


def bound_tenths(limit: float) -> int:
    """A bound in the contract's unit of 0.1, rounded down (179.96 -> 1799); at least 1 (0.1)."""
    return max(1, int(math.floor(round(float(limit) * 10, 6))))


@dataclass
class TrajectoryGrammar:
    """Character automaton of the contract, every number bounded to a plausible range.

    Args:
        max_abs_position_m: bound on |x| and |y| (m), read at one decimal, rounded down.
        max_velocity_kmh: bound on velocity (km/h, >= 0), likewise.

    Attributes:
        transitions: per state, {char: next state}.
        start: the initial state (0).
        final: the state after the closing brace (only the end token may follow).
        numbers: per number of the contract, in reading order, (state where it starts, state right after
            it), so a token read from the first to the second spells one whole number.
    """

    max_abs_position_m: float = 180.0
    max_velocity_kmh: float = 216.0
    transitions: list[dict[str, int]] = field(default_factory=list)
    start: int = 0
    final: int = -1
    numbers: list[tuple[int, int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        for name in ("max_abs_position_m", "max_velocity_kmh"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.1 <= v <= MAX_ABS_VALUE):
                raise ValueError(f"{name} must be in 0.1..{MAX_ABS_VALUE} (the contract has 3 integer digits), got {v}")
        pieces: list[tuple[str, object]] = []
        for i, key in enumerate(HORIZON_KEYS):
            pieces.append(("lit", ("{" if i == 0 else ", ") + f'"{key}": {{"x": '))
            pieces.append(("num", (True, self.max_abs_position_m)))
            pieces.append(("lit", ', "y": '))
            pieces.append(("num", (True, self.max_abs_position_m)))
            pieces.append(("lit", ', "velocity": '))
            pieces.append(("num", (False, self.max_velocity_kmh)))
            pieces.append(("lit", "}"))
        pieces.append(("lit", "}"))
        self.transitions = []
        self.numbers = []
        for kind, arg in pieces:
            if kind == "lit":
                for ch in str(arg):
                    s = self._new()
                    self.transitions[s][ch] = s + 1
            else:
                signed, limit = arg  # type: ignore[misc]
                self._add_number(signed, bound_tenths(limit))
        self.final = self._new()

    def _new(self) -> int:
        self.transitions.append({})
        return len(self.transitions) - 1

    def _add_number(self, signed: bool, limit_tenths: int) -> None:
        """``-?(0|[1-9][0-9]*)\\.[0-9]`` with |value| <= limit_tenths / 10, as forward-numbered states.

        A digit-by-digit comparison with the bound's integer part D (L digits): after k integer digits a
        state remembers whether the prefix is below, equal to or above D's first k digits. Fewer than L
        digits is always in range; exactly L digits needs "below", or "equal" and a tenth digit <= the
        bound's. Sub-states: START, [NEG], ZERO, (k, cmp) for k = 1..L, DOT_FREE, DOT_TIGHT, EXIT.
        """
        digits, tenth = str(limit_tenths // 10), limit_tenths % 10
        n = len(digits)
        base = len(self.transitions)
        start = base
        neg = base + 1 if signed else None
        zero = base + (2 if signed else 1)
        cmps = ("lt", "eq", "gt")
        ints = {(k, c): zero + 1 + 3 * (k - 1) + j for k in range(1, n + 1) for j, c in enumerate(cmps)}
        dot_free = zero + 1 + 3 * n
        dot_tight = dot_free + 1
        exit_state = dot_tight + 1
        for _ in range(exit_state - base):
            self._new()
        self.numbers.append((start, exit_state))  # exit_state is the next piece's first state
        t = self.transitions

        def cmp(c: str, k: int, prev: str) -> str:
            if prev != "eq":
                return prev
            return "lt" if c < digits[k] else ("eq" if c == digits[k] else "gt")

        def go(src: int, c: str, k: int, state: str) -> None:  # read digit c as integer digit k+1 (0-based k)
            if state == "gt" and k + 1 == n:
                return  # as many digits as the bound and larger: out of range
            t[src][c] = ints[(k + 1, state)]

        for s in [start] + ([neg] if neg is not None else []):
            t[s]["0"] = zero
            for c in _DIGITS[1:]:
                go(s, c, 0, cmp(c, 0, "eq"))
        if neg is not None:
            t[start]["-"] = neg
        t[zero]["."] = dot_tight if digits == "0" else dot_free
        for (k, c_state), s in ints.items():
            if k < n:
                t[s]["."] = dot_free  # fewer integer digits than the bound
                for c in _DIGITS:
                    go(s, c, k, cmp(c, k, c_state))
            elif c_state == "lt":
                t[s]["."] = dot_free
            elif c_state == "eq":
                t[s]["."] = dot_tight
        for c in _DIGITS:
            t[dot_free][c] = exit_state
            if int(c) <= tenth:
                t[dot_tight][c] = exit_state

    @property
    def n_states(self) -> int:
        return len(self.transitions)

    def run(self, state: int, text: str) -> int | None:
        """State after reading ``text`` from ``state``, or None if the text leaves the language."""
        for ch in text:
            if state < 0 or state >= len(self.transitions):
                return None
            nxt = self.transitions[state].get(ch)
            if nxt is None:
                return None
            state = nxt
        return state

    def accepts(self, text: str) -> bool:
        return self.run(self.start, text) == self.final

    def alphabet(self) -> set[str]:
        return {c for t in self.transitions for c in t}


class ConstraintTables:
    """Per-state allowed tokens of a vocabulary under a ``TrajectoryGrammar``.

    Attributes:
        allowed: per state, LongTensor of allowed token ids (the final state: the end token).
        next_state: per state, {token id: next state}.
        next_dist: per state, LongTensor aligned with ``allowed``: tokens still needed after taking it.
        dist: per state, fewest tokens (end token included) to finish; ``math.inf`` when impossible.
        whole_numbers: per state where a number starts, (token ids, their values as float64), ascending by
            value: the tokens that spell one whole in-range number there (``12.3``); empty for a vocabulary
            that cuts numbers into pieces. With the sign spelt apart, also the state after a number's minus
            sign, holding the unsigned magnitudes that finish the number there.
        signs: per state where a signed number starts, when the vocabulary spells the sign apart (no whole
            negative token there, a ``-`` token and whole magnitudes after it): (the ``-`` token id, the state
            after it).
    """

    def __init__(self, tokenizer, grammar: TrajectoryGrammar, end_token_id: int) -> None:
        import torch

        from kept_lib.vlm.tokenizer import token_strings

        self.grammar = grammar
        self.end_token_id = int(end_token_id)
        strings = token_strings(tokenizer)
        alpha = grammar.alphabet()
        by_first: dict[str, list[tuple[int, str]]] = {}
        for i, s in enumerate(strings):
            if s and all(c in alpha for c in s):
                by_first.setdefault(s[0], []).append((i, s))
        n = grammar.n_states
        self.next_state: list[dict[int, int]] = [dict() for _ in range(n)]
        for state in range(n):
            if state == grammar.final:
                continue
            for ch in grammar.transitions[state]:
                for tid, s in by_first.get(ch, ()):
                    nxt = grammar.run(state, s)
                    if nxt is not None:
                        self.next_state[state][tid] = nxt
        dist = [math.inf] * n
        dist[grammar.final] = 1
        for state in range(n - 1, -1, -1):  # transitions go forward: reverse order is topological
            if state == grammar.final:
                continue
            best = min((dist[s] for s in self.next_state[state].values()), default=math.inf)
            dist[state] = 1 + best
        self.dist = dist
        self.allowed = []
        self.next_dist = []
        big = 1 << 30
        for state in range(n):
            if state == grammar.final:
                ids = [self.end_token_id]
                nd = [0]
            else:
                items = sorted(self.next_state[state].items())
                ids = [t for t, _ in items]
                nd = [dist[s] if dist[s] != math.inf else big for _, s in items]
            self.allowed.append(torch.tensor(ids, dtype=torch.long))
            self.next_dist.append(torch.tensor(nd, dtype=torch.long))
        if dist[grammar.start] == math.inf:
            raise ValueError("this tokenizer cannot spell the trajectory contract (a required character has no token)")
        self.whole_numbers: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self.signs: dict[int, tuple[int, int]] = {}

        def whole_tokens(state: int, after: int) -> list[tuple[float, int]]:
            return sorted((float(strings[t]), t) for t, nxt in self.next_state[state].items() if nxt == after)

        def as_tensors(whole: list[tuple[float, int]]) -> tuple[torch.Tensor, torch.Tensor]:
            return (torch.tensor([t for _, t in whole], dtype=torch.long),
                    torch.tensor([v for v, _ in whole], dtype=torch.float64))

        for start, after in grammar.numbers:
            whole = whole_tokens(start, after)
            if whole:
                self.whole_numbers[start] = as_tensors(whole)
            if whole and whole[0][0] < 0:
                continue  # negative numbers are whole tokens: the sign is not spelt apart
            for tid, nxt in self.next_state[start].items():
                magnitudes = whole_tokens(nxt, after) if strings[tid] == "-" else []
                if magnitudes:
                    self.signs[start] = (tid, nxt)
                    self.whole_numbers[nxt] = as_tensors(magnitudes)

    @property
    def min_tokens(self) -> int:
        """Fewest generated tokens (end token included) of any contract instance with this vocabulary."""
        return int(self.dist[self.grammar.start])


_TABLE_CACHE: dict[tuple[int, int, int, int, int], tuple[object, ConstraintTables]] = {}


def get_constraint_tables(tokenizer, end_token_id: int, bounds: ValueBounds | None = None) -> ConstraintTables:
    """Cached ``ConstraintTables`` for (tokenizer, end token, value bounds; None: ``ValueBounds()``)."""
    bounds = bounds if bounds is not None else ValueBounds()
    pos, vel = bound_tenths(bounds.max_abs_position_m), bound_tenths(bounds.max_velocity_kmh)
    key = (id(tokenizer), len(tokenizer), int(end_token_id), pos, vel)
    hit = _TABLE_CACHE.get(key)
    if hit is not None and hit[0] is tokenizer:
        return hit[1]
    grammar = TrajectoryGrammar(max_abs_position_m=pos / 10, max_velocity_kmh=vel / 10)
    tables = ConstraintTables(tokenizer, grammar, end_token_id)
    _TABLE_CACHE[key] = (tokenizer, tables)  # holds the tokenizer so its id is not reused
    return tables


def end_token_id_of(tokenizer) -> int:
    """The token that closes an assistant turn: ``<|im_end|>`` for Qwen chat models, else eos."""
    tid = tokenizer.convert_tokens_to_ids("<|im_end|>")
    if tid is None or tid == getattr(tokenizer, "unk_token_id", None):
        tid = tokenizer.eos_token_id
    if tid is None:
        raise ValueError("tokenizer has neither <|im_end|> nor an eos token")
    return int(tid)


class TrajectoryJSONLogitsProcessor(LogitsProcessor):
    """A transformers ``LogitsProcessor`` that makes each row's continuation a contract instance.

    One instance serves one ``generate()`` call (it remembers the prompt length and each row's automaton
    state); make a new one per call, or call ``reset()``. Construction is cheap once the tables are cached.

    Args:
        tokenizer: the model's tokenizer (tiny or a real Qwen one).
        end_token_id: the token forced after the closing brace (default ``<|im_end|>``); pass the same id
            as ``eos_token_id`` to ``generate`` so the row stops there.
        max_new_tokens: the generation budget; when given, the processor steers so the contract always
            finishes within it. Raises ValueError if the budget is below the shortest instance.
        bounds: the plausible range of every number (``PredictConfig.bounds``); None: ``ValueBounds()``
            (|x|, |y| <= 180 m, velocity 0..216 km/h).
        number_choice: ``"token"`` (generate() picks every token), ``"median"`` or ``"mean"`` (each number is
            the median of the model's distribution over whole-number tokens, or the token nearest its mean;
            module docstring). Raises ValueError for ``"median"`` / ``"mean"`` with a vocabulary that cuts
            numbers into pieces.
    """

    def __init__(self, tokenizer, end_token_id: int | None = None, max_new_tokens: int | None = None,
                 bounds: ValueBounds | None = None, number_choice: str = "token") -> None:
        self.end_token_id = end_token_id_of(tokenizer) if end_token_id is None else int(end_token_id)
        self.tables = get_constraint_tables(tokenizer, self.end_token_id, bounds)
        if number_choice not in NUMBER_CHOICES:
            raise ValueError(f"number_choice must be one of {NUMBER_CHOICES}, got {number_choice!r}")
        if number_choice != "token" and any(start not in self.tables.whole_numbers
                                            for start, _ in self.tables.grammar.numbers):
            raise ValueError(
                f"number_choice={number_choice!r} needs a vocabulary that spells every number of the contract as one "
                "token; this tokenizer splits numbers into pieces (e.g. Qwen2's digits): use number_choice='token'"
            )
        self.number_choice = number_choice
        if max_new_tokens is not None and max_new_tokens < self.tables.min_tokens:
            raise ValueError(
                f"max_new_tokens={max_new_tokens} is too small: the shortest contract instance needs "
                f"{self.tables.min_tokens} tokens with this tokenizer"
            )
        self.max_new_tokens = max_new_tokens
        self.reset()

    def reset(self) -> None:
        self._prompt_len: int | None = None
        self._states: list[int] = []

    def __call__(self, input_ids, scores):
        """input_ids (B, T) prompt + generated so far; scores (B, V) next-token logits -> masked scores."""
        import torch

        g = self.tables.grammar
        bsz, seq_len = input_ids.shape
        if self._prompt_len is None or len(self._states) != bsz or seq_len <= self._prompt_len:
            self._prompt_len = seq_len
            self._states = [g.start] * bsz
        else:
            last = input_ids[:, -1].tolist()
            for b in range(bsz):
                s = self._states[b]
                if s == g.final or s < 0:
                    self._states[b] = g.final  # finished (the row now repeats pad / end tokens)
                    continue
                self._states[b] = self.tables.next_state[s].get(int(last[b]), -1)
        generated = seq_len - self._prompt_len
        out = torch.full_like(scores, -math.inf)
        for b in range(bsz):
            s = self._states[b]
            if s < 0:  # a token outside the grammar was forced from outside: let the row end
                ids = torch.tensor([self.end_token_id])
            else:
                ids = self.tables.allowed[s]
                if self.max_new_tokens is not None:
                    remaining = self.max_new_tokens - generated  # tokens still allowed, this one included
                    keep = self.tables.next_dist[s] <= remaining - 1
                    if not bool(keep.all()):
                        ids = ids[keep]
            ids = ids[ids < scores.shape[1]]
            if self.number_choice != "token" and s in self.tables.signs:
                ids = chosen_sign_or_number(self.number_choice, scores[b], ids, self.tables.signs[s][0],
                                            *self.tables.whole_numbers[s])
            elif self.number_choice != "token" and s in self.tables.whole_numbers:
                ids = chosen_number_token(self.number_choice, scores[b], ids, *self.tables.whole_numbers[s])
            out[b, ids] = scores[b, ids]
        return out


def chosen_sign_or_number(rule: str, row_scores, allowed, minus_id: int, whole_ids, whole_values):
    """(1,) where a signed number starts and the sign is spelt apart: the ``-`` token if the model gives it more
    probability than all allowed whole non-negative numbers together, else ``chosen_number_token`` over them.

    Args:
        rule: ``"median"`` / ``"mean"`` (``chosen_number_token``).
        row_scores: (V,) one row's next-token logits.
        allowed: (A,) token ids the grammar and the token budget allow here.
        minus_id: the ``-`` token.
        whole_ids, whole_values: (N,) the whole non-negative numbers that may start here, ascending by value.
    """
    import torch

    usable = whole_ids[torch.isin(whole_ids, allowed)]  # (n,)
    if bool((allowed == minus_id).any()) and len(usable) > 0:
        prob_minus = torch.softmax(torch.cat([row_scores[minus_id].reshape(1), row_scores[usable]]).double(), 0)[0]
        if float(prob_minus) > 0.5:
            return torch.tensor([minus_id], dtype=allowed.dtype)
    return chosen_number_token(rule, row_scores, allowed, whole_ids, whole_values)


def chosen_number_token(rule: str, row_scores, allowed, whole_ids, whole_values):
    """(1,) the whole-number token that ``rule`` (``"median"`` / ``"mean"``) picks under ``row_scores``.

    Args:
        rule: ``"median"``: the smallest value whose cumulative probability reaches 0.5; ``"mean"``: the value
            nearest to the mean (the smaller one on a tie).
        row_scores: (V,) one row's next-token logits.
        allowed: (A,) token ids the grammar and the token budget allow here, all inside ``row_scores``.
        whole_ids, whole_values: (N,) the state's whole-number tokens and their values, ascending by value;
            only those in ``allowed`` count, and the distribution is renormalised over them.

    Returns ``allowed`` unchanged when none of the whole-number tokens is allowed.
    """
    import torch

    usable = torch.isin(whole_ids, allowed)  # (N,) bool: allowed is already cut to the model's vocabulary
    if not bool(usable.any()):
        return allowed
    ids, values = whole_ids[usable], whole_values[usable]  # (n,), (n,) ascending by value
    prob = torch.softmax(row_scores[ids].double(), dim=0)  # (n,)
    if rule == "median":
        pick = int(torch.searchsorted(torch.cumsum(prob, 0), torch.tensor(0.5, dtype=torch.float64)))
        pick = min(pick, len(ids) - 1)  # rounding can leave the last cumulative sum a hair under 0.5
    else:
        pick = int(torch.argmin((values - (prob * values).sum()).abs()))  # first minimum: the smaller value
    return ids[pick].reshape(1)

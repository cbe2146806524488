import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from _vlm_helpers import make_clip_rows
from kept_lib.vlm.constrained import (
    ConstraintTables,
    TrajectoryGrammar,
    TrajectoryJSONLogitsProcessor,
    end_token_id_of,
)
from kept_lib.vlm.config import ValueBounds
from kept_lib.vlm.contract import FailureReason, format_trajectory, parse_trajectory
from kept_lib.vlm.chat_encoding import encode_batch
from kept_lib.vlm.prompts import build_messages, prompt_corpus
from kept_lib.vlm.scene_inputs import scene_from_clip_row
from kept_lib.vlm.tokenizer import build_tiny_tokenizer


def test_grammar_is_exactly_the_canonical_format():
    g = TrajectoryGrammar(max_abs_position_m=999.9, max_velocity_kmh=999.9)
    rng = np.random.RandomState(0)
    for _ in range(200):
        txt = format_trajectory(rng.uniform(-999, 999, 6), rng.uniform(-50, 50, 6), rng.uniform(0, 80, 6))
        assert g.accepts(txt), txt
    ok = format_trajectory([1, 2, 3, 4, 5, 6], [0] * 6, [5] * 6)
    bad = [
        ok[:-1],
        ok + " ",
        ok.replace('"x": 1.0', '"x": 1.00'),
        ok.replace('"x": 1.0', '"x": 01.0'),
        ok.replace('"x": 1.0', '"x": 1'),
        ok.replace('"x": 1.0', '"x": 1000.0'),
        ok.replace('"velocity": 18.0', '"velocity": -18.0', 1),
        ok.replace(", ", ",", 1),
        ok.replace("0.5 seconds", "0.5 second"),
    ]
    for b in bad:
        assert not g.accepts(b), b


@pytest.mark.parametrize("pos, vel", [(180.0, 216.0), (42.5, 90.0), (0.3, 0.1), (999.9, 999.9)])
def test_grammar_bounds_every_number_exactly(pos, vel):
    """Every one-decimal number 0..999.9 (both signs): accepted iff within the bound, for x, y and velocity."""
    g = TrajectoryGrammar(max_abs_position_m=pos, max_velocity_kmh=vel)
    zero = format_trajectory([0] * 6, [0] * 6, [0] * 6)
    assert g.accepts(zero)
    # the automaton state where each number of the first waypoint starts, and the text that must follow it
    slots = [(zero.index(f'"{f}": ') + len(f'"{f}": '), after, lim) for f, after, lim in
             (("x", ", ", pos), ("y", ", ", pos), ("velocity", "}", vel))]
    for at, after, lim in slots:
        state = g.run(g.start, zero[:at])
        for tenths in range(10000):
            v = f"{tenths // 10}.{tenths % 10}"
            inside = tenths <= round(lim * 10)
            assert (g.run(state, v + after) is not None) == inside, v
            if after == ", ":  # x and y are signed
                assert (g.run(state, "-" + v + after) is not None) == inside, v
        assert g.run(state, "1000.0" + after) is None and g.run(state, "01.0" + after) is None


def test_parser_fails_out_of_range_values():
    txt = format_trajectory([1, 2, 353.7, 4, 5, 6], [0] * 6, [5] * 6)
    res = parse_trajectory(txt)
    assert not res.ok and res.reason is FailureReason.OUT_OF_RANGE and "1.5 seconds.x = 353.7" in res.detail
    assert parse_trajectory(txt, ValueBounds(max_abs_position_m=400.0)).ok
    fast = format_trajectory([1] * 6, [0] * 6, [70] * 6)  # 252 km/h
    assert parse_trajectory(fast).reason is FailureReason.OUT_OF_RANGE


@pytest.fixture(scope="module", params=["numbers", "number_parts", "sign_apart", "qwen"])
def tokenizer(request):
    return build_tiny_tokenizer(prompt_corpus(0, 32), 2048, request.param)


def _simulate(tokenizer, n_rows, max_new, seed, bias=None, bounds=None, number_choice="token"):
    """Decode with random logits (no model) through the processor: the worst case for a constraint.

    ``bias`` (V,) is added to every step's logits (a model that prefers some tokens)."""
    proc = TrajectoryJSONLogitsProcessor(tokenizer, max_new_tokens=max_new, bounds=bounds, number_choice=number_choice)
    g = torch.Generator().manual_seed(seed)
    ids = torch.zeros((n_rows, 3), dtype=torch.long)
    done = torch.zeros(n_rows, dtype=torch.bool)
    for _ in range(max_new):
        scores = torch.randn((n_rows, len(tokenizer) + 7), generator=g) * 5  # model vocab may be padded
        if bias is not None:
            scores = scores + bias
        nxt = proc(ids, scores).argmax(dim=1)
        nxt[done] = tokenizer.pad_token_id
        done |= nxt == proc.end_token_id
        ids = torch.cat([ids, nxt[:, None]], dim=1)
        if done.all():
            break
    return proc, [tokenizer.decode(r[3:], skip_special_tokens=True) for r in ids], done


def test_random_logits_always_give_the_contract(tokenizer):
    proc, texts, done = _simulate(tokenizer, 64, 200, seed=0)
    assert done.all()
    for t in texts:
        assert TrajectoryGrammar().accepts(t), t
        assert parse_trajectory(t).ok


def _prefers_big_numbers(tokenizer):
    """Logit bias (V + 7,) of a model that wants the largest numbers: +100 for a run of '9's, -100 for a
    token that closes the integer part early (holds a '.' after other characters)."""
    from kept_lib.vlm.tokenizer import token_strings

    bias = torch.zeros(len(tokenizer) + 7)
    for i, s in enumerate(token_strings(tokenizer)):
        s = s or ""  # special tokens have no string
        bias[i] = 100.0 * (s != "" and set(s) == {"9"}) - 100.0 * ("." in s and s != ".")
    return bias


@pytest.mark.parametrize("bounds", [ValueBounds(), ValueBounds(max_abs_position_m=42.5, max_velocity_kmh=90.0)])
def test_a_model_preferring_huge_values_stays_in_range(tokenizer, bounds):
    bias = _prefers_big_numbers(tokenizer)
    wide = ValueBounds(max_abs_position_m=999.9, max_velocity_kmh=999.9)
    _, free, _ = _simulate(tokenizer, 16, 200, seed=2, bias=bias, bounds=wide)
    free_vals = [parse_trajectory(t, wide) for t in free]
    assert max(np.abs(r.x).max() for r in free_vals) > 900  # the bias does push the numbers up (test bites)
    proc, texts, done = _simulate(tokenizer, 16, 200, seed=2, bias=bias, bounds=bounds)
    assert done.all()
    parsed = [parse_trajectory(t, bounds) for t in texts]
    assert all(r.ok for r in parsed), [t for t, r in zip(texts, parsed) if not r.ok][:2]
    xy = np.concatenate([np.abs(np.r_[r.x, r.y]) for r in parsed])
    kmh = np.concatenate([r.speed_mps * 3.6 for r in parsed])
    assert xy.max() <= bounds.max_abs_position_m + 1e-9 and kmh.max() <= bounds.max_velocity_kmh + 1e-6
    assert xy.max() >= 9.9  # still the model's big digits, only cut where the bound needs it


def test_budget_is_respected_at_the_minimum(tokenizer):
    tables = ConstraintTables(tokenizer, TrajectoryGrammar(), end_token_id_of(tokenizer))
    proc, texts, done = _simulate(tokenizer, 32, tables.min_tokens, seed=1)
    assert done.all() and all(parse_trajectory(t).ok for t in texts)
    with pytest.raises(ValueError, match="too small"):
        TrajectoryJSONLogitsProcessor(tokenizer, max_new_tokens=tables.min_tokens - 1)


def test_qwen_boundaries_are_harder_than_the_default(tokenizer):
    tables = ConstraintTables(tokenizer, TrajectoryGrammar(), end_token_id_of(tokenizer))
    assert 20 < tables.min_tokens < 200


def _generate(model, processor, chats, constrained, max_new=96, seed=0):
    batch = encode_batch(processor, chats, add_generation_prompt=True)
    end = end_token_id_of(processor.tokenizer)
    kw = dict(max_new_tokens=max_new, do_sample=True, temperature=1.0, top_k=0, top_p=1.0,
              eos_token_id=[end], pad_token_id=processor.tokenizer.pad_token_id)
    if constrained:
        kw["logits_processor"] = [TrajectoryJSONLogitsProcessor(processor.tokenizer, max_new_tokens=max_new)]
    torch.manual_seed(seed)
    with torch.inference_mode():
        out = model.generate(**batch, **kw)
    return processor.tokenizer.batch_decode(out[:, batch["input_ids"].shape[1]:], skip_special_tokens=True)


@pytest.mark.slow
def test_fifty_of_fifty_generations_parse_with_random_weights(tiny_vlm, tmp_path):
    model, processor = tiny_vlm
    rows = make_clip_rows(tmp_path, 5, "test", seed=3).to_dict("records")
    scenes = [scene_from_clip_row(r, tmp_path, (56, 56), with_future=False) for r in rows]
    chats = [build_messages(s, [], include_ego_status=True) for s in scenes] * 5  # 25 chats, sampled
    on = _generate(model, processor, chats, True, seed=0) + _generate(model, processor, chats, True, seed=1)
    off = _generate(model, processor, chats, False, seed=0) + _generate(model, processor, chats, False, seed=1)
    on_ok = [parse_trajectory(t).ok for t in on]
    off_ok = [parse_trajectory(t).ok for t in off]
    failure_rate_off = 1 - float(np.mean(off_ok))
    print(json.dumps({"constrained_parsed": int(sum(on_ok)), "n": len(on), "unconstrained_failure_rate": failure_rate_off}))
    assert len(on) == 50 and all(on_ok), [t for t, ok in zip(on, on_ok) if not ok][:3]
    assert len(set(on)) > 10  # sampling explored many different contract instances
    assert 0.0 <= failure_rate_off <= 1.0


# ------------------------------------------------------------------------- number_choice: median / mean

_WHOLE_NUMBER = r"-?(0|[1-9][0-9]{0,2})\.[0-9]"


def _naive_number_token(rule, strings, scores, signed, bound):
    """The rules written out: softmax over every whole in-range number token, then its median or mean."""
    cands = sorted((float(s), i) for i, s in enumerate(strings)
                   if s and re.fullmatch(_WHOLE_NUMBER, s) and (signed or not s.startswith("-")) and abs(float(s)) <= bound)
    prob = np.exp(np.array([float(scores[i]) for _, i in cands], dtype=np.float64))
    prob /= prob.sum()
    if rule == "median":
        total = 0.0
        for (v, i), p in zip(cands, prob):
            total += p
            if total >= 0.5:
                return i
        return cands[-1][1]
    mean = sum(p * v for (v, _), p in zip(cands, prob))
    return min(cands, key=lambda c: (abs(c[0] - mean), c[0]))[1]


@pytest.fixture(scope="module")
def numbers_tokenizer():
    return build_tiny_tokenizer(prompt_corpus(0, 32), 2048, "numbers")


@pytest.mark.parametrize("rule", ["median", "mean"])
def test_number_choice_forces_the_naive_rules_token_at_every_number(numbers_tokenizer, rule):
    """Random logits through the processor; wherever a number starts, the one token it leaves is the naive
    rule's, and the text is a contract instance."""
    from kept_lib.vlm.tokenizer import token_strings

    tok = numbers_tokenizer
    strings = token_strings(tok)
    bounds = ValueBounds()
    proc = TrajectoryJSONLogitsProcessor(tok, max_new_tokens=96, number_choice=rule)
    g = torch.Generator().manual_seed(5)
    ids = torch.zeros((1, 3), dtype=torch.long)
    checked = 0
    for _ in range(96):
        scores = torch.randn((1, len(tok) + 7), generator=g) * 3  # model vocab may be padded
        out = proc(ids, scores)
        text = tok.decode(ids[0, 3:], skip_special_tokens=True)
        at_number = [f != "velocity" for f in ("x", "y", "velocity") if text.endswith(f'"{f}": ')]
        if at_number:
            bound = bounds.max_abs_position_m if at_number[0] else bounds.max_velocity_kmh
            want = _naive_number_token(rule, strings, scores[0], at_number[0], bound)
            assert torch.isfinite(out[0]).nonzero().flatten().tolist() == [want]
            checked += 1
        nxt = out.argmax(dim=1)
        ids = torch.cat([ids, nxt[:, None]], dim=1)
        if int(nxt) == proc.end_token_id:
            break
    assert checked == 18  # x, y, velocity at six horizons
    assert parse_trajectory(tok.decode(ids[0, 3:], skip_special_tokens=True)).ok


def _first_value(tok, scores, rule):
    """The first number (the x at 0.5 s) the processor writes, sign included, when every step's logits are
    ``scores``."""
    prefix = tok('{"0.5 seconds": {"x": ', add_special_tokens=False)["input_ids"]
    ids = torch.tensor([[0] + prefix])
    proc = TrajectoryJSONLogitsProcessor(tok, max_new_tokens=96, number_choice=rule)
    for t in range(1, ids.shape[1]):  # the prompt is the first token: the rest is "generated"
        proc(ids[:, :t], scores)
    for _ in range(3):
        nxt = proc(ids, scores).argmax(dim=1)
        ids = torch.cat([ids, nxt[:, None]], dim=1)
    text = tok.decode(ids[0, 1 + len(prefix):], skip_special_tokens=True)
    return float(re.match(r"-?\d+\.\d", text).group(0))


def test_median_and_mean_take_the_middle_where_the_most_likely_token_takes_a_side(numbers_tokenizer):
    from kept_lib.vlm.tokenizer import token_strings

    tok = numbers_tokenizer
    strings = token_strings(tok)
    scores = torch.full((1, len(tok)), -40.0)
    three = [strings.index(s) for s in ("2.0", "3.0", "9.0")]
    scores[0, three] = torch.log(torch.tensor([0.4, 0.35, 0.25]))  # mode 2.0, median 3.0, mean 4.1
    assert _first_value(tok, scores, "token") == 2.0
    assert _first_value(tok, scores, "median") == 3.0
    assert abs(_first_value(tok, scores, "mean") - 4.1) <= 0.2  # to the nearest number token


@pytest.fixture(scope="module")
def sign_apart_tokenizer():
    return build_tiny_tokenizer(prompt_corpus(0, 32), 2048, "sign_apart")


def test_sign_apart_spells_a_value_and_its_negation_with_one_magnitude_token(sign_apart_tokenizer):
    from kept_lib.vlm.tokenizer import token_strings

    tok = sign_apart_tokenizer
    pieces = tok.convert_ids_to_tokens(tok("(-12.3, 12.3)", add_special_tokens=False)["input_ids"])
    assert pieces.count("12.3") == 2 and "-" in pieces
    strings = token_strings(tok)
    assert not any(s and s.startswith("-") and len(s) > 1 and s[1].isdigit() for s in strings)
    tables = TrajectoryJSONLogitsProcessor(tok, max_new_tokens=96, number_choice="mean").tables
    assert len(tables.signs) == 12  # x and y at six horizons; velocities have no sign


@pytest.mark.parametrize("minus_prob, want_sign", [(0.7, -1.0), (0.3, 1.0)])
def test_sign_apart_number_choice_takes_the_likelier_sign_then_the_rules_magnitude(sign_apart_tokenizer,
                                                                                  minus_prob, want_sign):
    from kept_lib.vlm.tokenizer import token_strings

    tok = sign_apart_tokenizer
    strings = token_strings(tok)
    scores = torch.full((1, len(tok)), -40.0)
    three = [strings.index(s) for s in ("2.0", "3.0", "9.0")]
    # the same magnitudes may follow the sign or start the number: mode 2.0, median 3.0, mean 4.1
    scores[0, three] = torch.log(torch.tensor([0.4, 0.35, 0.25]) * (1 - minus_prob))
    scores[0, strings.index("-")] = float(np.log(minus_prob))
    assert _first_value(tok, scores, "median") == want_sign * 3.0
    assert abs(_first_value(tok, scores, "mean") - want_sign * 4.1) <= 0.2
    # the paper's rule takes the single most likely token, here "-" in both cases (0.3 > 0.4 x 0.7)
    assert _first_value(tok, scores, "token") == -2.0


def test_sign_apart_number_choice_always_gives_the_contract(sign_apart_tokenizer):
    tok = sign_apart_tokenizer
    bias = torch.zeros(len(tok) + 7)
    bias[tok.convert_tokens_to_ids("-")] = 4.0  # often negative
    for rule in ("median", "mean"):
        _, texts, _ = _simulate(tok, 4, 160, seed=3, bias=bias, number_choice=rule)
        assert all(parse_trajectory(t).ok for t in texts), texts
        assert any("-" in t for t in texts)


@pytest.mark.parametrize("split", ["number_parts", "qwen"])
def test_number_choice_is_refused_when_numbers_are_several_tokens(split):
    tok = build_tiny_tokenizer(prompt_corpus(0, 8), 2048, split)
    for rule in ("median", "mean"):
        with pytest.raises(ValueError, match="splits numbers into pieces"):
            TrajectoryJSONLogitsProcessor(tok, max_new_tokens=400, number_choice=rule)
    TrajectoryJSONLogitsProcessor(tok, max_new_tokens=400)  # the default rule works with any split


def test_predictor_refuses_a_number_choice_its_tokenizer_cannot_serve_before_any_clip():
    """The demo decodes with ``mean``; a real checkpoint's digit tokenizer is a one-line config error at model
    load (``kept`` exits 2), not a crash in the first batch."""
    from types import SimpleNamespace

    from kept_lib.engine.stage_api import StageInputError
    from kept_lib.vlm.config import PredictConfig, VLMConfig
    from kept_lib.vlm.predict import Predictor

    tok = build_tiny_tokenizer(prompt_corpus(0, 8), 2048, "qwen")
    processor = SimpleNamespace(tokenizer=tok)
    with pytest.raises(StageInputError, match="predict config: number_choice='mean' .*use number_choice='token'"):
        Predictor(None, processor, VLMConfig(), PredictConfig(number_choice="mean", max_new_tokens=400), Path("."))
    Predictor(None, processor, VLMConfig(), PredictConfig(max_new_tokens=400), Path("."))  # token: fine


def test_number_choice_needs_the_grammar_and_no_sampling():
    from kept_lib.vlm.config import PredictConfig

    assert PredictConfig(number_choice="median").number_choice == "median"
    for bad in (dict(constrained=False), dict(do_sample=True)):
        with pytest.raises(ValueError, match="needs constrained=true and do_sample=false"):
            PredictConfig(number_choice="mean", **bad)

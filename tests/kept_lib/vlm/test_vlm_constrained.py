import json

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
from kept_lib.vlm.contract import format_trajectory, parse_trajectory
from kept_lib.vlm.prompts import build_messages, encode_batch, prompt_corpus, scene_from_clip_row
from kept_lib.vlm.tokenizer import build_tiny_tokenizer


def test_grammar_is_exactly_the_canonical_format():
    g = TrajectoryGrammar()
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


@pytest.fixture(scope="module", params=["numbers", "qwen"])
def tokenizer(request):
    return build_tiny_tokenizer(prompt_corpus(0, 32), 2048, request.param)


def _simulate(tokenizer, n_rows, max_new, seed):
    """Decode with random logits (no model) through the processor: the worst case for a constraint."""
    proc = TrajectoryJSONLogitsProcessor(tokenizer, max_new_tokens=max_new)
    g = torch.Generator().manual_seed(seed)
    ids = torch.zeros((n_rows, 3), dtype=torch.long)
    done = torch.zeros(n_rows, dtype=torch.bool)
    for _ in range(max_new):
        scores = torch.randn((n_rows, len(tokenizer) + 7), generator=g) * 5  # model vocab may be padded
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

import numpy as np
import pytest

from kept_lib.vlm.contract import format_trajectory
from kept_lib.vlm.prompts import prompt_corpus
from kept_lib.vlm.tokenizer import IM_END, QWEN2VL_CHAT_TEMPLATE, SPECIAL_TOKENS, build_tiny_tokenizer, token_strings


def test_deterministic_and_special_tokens():
    a = build_tiny_tokenizer(prompt_corpus(0, 16), vocab_size=800)
    b = build_tiny_tokenizer(prompt_corpus(0, 16), vocab_size=800)
    assert a.get_vocab() == b.get_vocab()
    ids = a.convert_tokens_to_ids(list(SPECIAL_TOKENS))
    assert ids == list(range(len(SPECIAL_TOKENS)))  # Qwen's order, one token each
    assert a.eos_token == IM_END and a.pad_token == "<|endoftext|>" and a.padding_side == "left"
    assert a.chat_template == QWEN2VL_CHAT_TEMPLATE
    for tok in SPECIAL_TOKENS:
        assert a.tokenize(f"x{tok}y").count(tok) == 1


def test_round_trips_prompt_and_answer_text():
    tok = build_tiny_tokenizer(prompt_corpus(0, 16), vocab_size=800)
    rng = np.random.RandomState(0)
    texts = prompt_corpus(3, 4) + [format_trajectory(rng.normal(0, 30, 6), rng.normal(0, 3, 6), rng.uniform(0, 20, 6))]
    texts.append("unseen words, ünïcode and 12345.678 survive byte-level BPE")
    for t in texts:
        assert tok.decode(tok(t)["input_ids"]) == t


def test_default_split_keeps_numbers_whole_and_qwen_split_single_digits():
    corpus = prompt_corpus(0, 32)
    ans = format_trajectory([12.3, 2, 3, 4, 5, 6], [-0.4, 0, 0, 0, 0, 0], [5] * 6)
    numbers = build_tiny_tokenizer(corpus, 2048, "numbers")
    qwen = build_tiny_tokenizer(corpus, 2048, "qwen")
    n_num, n_qwen = len(numbers(ans)["input_ids"]), len(qwen(ans)["input_ids"])
    assert n_num < 70 < 150 < n_qwen, (n_num, n_qwen)
    assert all(len(t.strip("Ġ-")) <= 1 for t in qwen.tokenize("123.4") if t.strip("Ġ-").isdigit())


def test_token_strings_match_decode():
    tok = build_tiny_tokenizer(prompt_corpus(0, 8), vocab_size=600)
    strings = token_strings(tok)
    assert len(strings) == len(tok)
    for i, s in enumerate(strings):
        if i < len(SPECIAL_TOKENS):
            assert s is None
        elif s is not None:
            assert s == tok.decode([i])


def test_number_parts_cuts_every_number_into_the_same_sign_integer_and_fraction_tokens():
    corpus = prompt_corpus(0, 32)
    tok = build_tiny_tokenizer(corpus, 2048, "number_parts")
    for v in ("-29.7", "29.7", "-0.3", "0.3", "147.0", "3.9"):
        sign, whole, frac = ("-" if v.startswith("-") else ""), v.lstrip("-").split(".")[0], "." + v.split(".")[1]
        expected = ([tok.convert_tokens_to_ids("-")] if sign else []) + [tok.convert_tokens_to_ids(whole),
                                                                        tok.convert_tokens_to_ids(frac)]
        assert tok(v, add_special_tokens=False)["input_ids"] == expected, v
        # ... wherever it stands in a text
        text = f'{{"x": {v}, "y": 0.0}}'
        ids = tok(text, add_special_tokens=False)["input_ids"]
        assert any(ids[i:i + len(expected)] == expected for i in range(len(ids))), v
        assert tok.decode(ids) == text
    ans = format_trajectory([12.3, 2, 3, 4, 5, 6], [-0.4, 0, 0, 0, 0, 0], [5] * 6)
    assert len(tok(ans)["input_ids"]) < 110  # more than "numbers" (~50), far fewer than digit by digit (~180)
    with pytest.raises(ValueError, match="pre_split"):
        build_tiny_tokenizer(corpus, 2048, "digits")

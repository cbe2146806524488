"""The tiny backbone's tokenizer, Qwen2-VL's chat template, and the decoded strings of any vocabulary.

The tiny tokenizer is a byte-level BPE built with the ``tokenizers`` library, trained here on a corpus of
our own prompts and contract answers (deterministic: same corpus, same vocabulary), plus Qwen's special
tokens and chat template. Two pre-tokenizations:

- ``"numbers"`` (default): each signed decimal number is its own word and everything between numbers is
  one word, so BPE learns whole JSON literals (``' seconds": {"x": '``) and whole numbers (``'-0.1'``).
  A contract answer is ~50 tokens instead of ~180, and a K=2 prompt ~3x shorter: this is what keeps the
  CPU demo inside its time budget.
- ``"number_parts"``: each number is cut into its sign, its integer part and its fraction (``-29.7`` ->
  ``-`` ``29`` ``.7``), and every integer part up to ``NUMBER_PART_MAX`` is in the vocabulary, so a value
  is always the same tokens wherever it appears (``"numbers"`` lets BPE merge a number's characters
  however its corpus counts fall: ``-29.7`` -> ``-2`` ``9.7``, ``-20.0`` whole). ~2.5 tokens per number.
- ``"sign_apart"``: as ``"numbers"``, but a minus sign is a token of its own (``-29.7`` -> ``-`` ``29.7``), so
  a value and its negation share the magnitude token: the past positions of the prompt (negative x) and the
  future of the answer (positive x) spell the same distance with the same token, and mirroring the past
  into the future (constant velocity) is copying a token. One more token per negative number.
- ``"qwen"``: Qwen2's own split regex (digits one by one, punctuation runs together), i.e. the token
  boundaries of the real Qwen tokenizer on our text; used to test the constrained decoder under them.
"""

from __future__ import annotations

from collections.abc import Iterable
from functools import lru_cache

#: Qwen2-VL's special tokens, in Qwen's id order (endoftext, im_start, im_end, ..., vision pads).
SPECIAL_TOKENS: tuple[str, ...] = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
)
IM_END = "<|im_end|>"
PAD = "<|endoftext|>"
IMAGE_PAD = "<|image_pad|>"

#: Qwen2's pre-tokenizer split pattern (from its tokenizer.json).
QWEN2_SPLIT_PATTERN = (
    r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+"
)

#: Qwen2-VL-Instruct's chat template (image/video items become <|vision_start|><|image_pad|><|vision_end|>,
#: which the processor expands to one pad per visual token).
QWEN2VL_CHAT_TEMPLATE = (
    "{% set image_count = namespace(value=0) %}{% set video_count = namespace(value=0) %}"
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}<|im_end|>\n"
    "{% else %}{% for content in message['content'] %}"
    "{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}"
    "{% set image_count.value = image_count.value + 1 %}{% if add_vision_id %}Picture {{ image_count.value }}: {% endif %}"
    "<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif content['type'] == 'video' or 'video' in content %}"
    "{% set video_count.value = video_count.value + 1 %}{% if add_vision_id %}Video {{ video_count.value }}: {% endif %}"
    "<|vision_start|><|video_pad|><|vision_end|>"
    "{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n"
    "{% endif %}{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


#: Pre-tokenizer split of the default tiny tokenizer: signed decimal numbers are isolated words.
NUMBER_SPLIT_PATTERN = r"-?\d+(?:\.\d+)?"
#: Pre-tokenizer split of ``"number_parts"``: a minus sign, an integer part and a fraction are each a word.
NUMBER_PARTS_SPLIT_PATTERN = r"-|\d+|\.\d+"
#: ``"number_parts"`` puts every integer part 0..NUMBER_PART_MAX (and ``.0``-``.9``) in the vocabulary.
NUMBER_PART_MAX = 199
#: Pre-tokenizer split of ``"sign_apart"``: a minus sign and each unsigned decimal number are isolated words.
SIGN_APART_SPLIT_PATTERN = r"-|\d+(?:\.\d+)?"
PRE_SPLITS = {"numbers": NUMBER_SPLIT_PATTERN, "number_parts": NUMBER_PARTS_SPLIT_PATTERN,
              "sign_apart": SIGN_APART_SPLIT_PATTERN, "qwen": QWEN2_SPLIT_PATTERN}


def build_tiny_tokenizer(corpus: Iterable[str], vocab_size: int = 2048, pre_split: str = "numbers"):
    """Train a byte-level BPE tokenizer on ``corpus`` and wrap it for transformers.

    Args:
        corpus: training texts (our prompts and contract answers); the same corpus gives the same vocabulary.
        vocab_size: target vocabulary size including the 256 byte symbols and the special tokens.
        pre_split: "numbers" (isolate numbers; default), "number_parts" (sign, integer part, fraction),
            "sign_apart" (minus sign, unsigned number) or "qwen" (Qwen2's regex: single digits); see the
            module docstring.

    Returns:
        A transformers fast tokenizer (``PreTrainedTokenizerFast``) with eos ``<|im_end|>``, pad
        ``<|endoftext|>``, left padding (generation) and Qwen2-VL's chat template.
    """
    from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE(unk_token=None, byte_fallback=False))
    if pre_split not in PRE_SPLITS:
        raise ValueError(f"pre_split must be one of {sorted(PRE_SPLITS)}, got {pre_split!r}")
    pattern = PRE_SPLITS[pre_split]
    texts = list(corpus)
    if pre_split == "number_parts":
        # every part a word of its own, so BPE merges each one whole whatever the corpus's numbers were
        texts.append(" ".join([str(i) for i in range(NUMBER_PART_MAX + 1)] + [f".{d}" for d in range(10)]))
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(pattern), behavior="isolated", invert=False),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=list(SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(texts, trainer)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        eos_token=IM_END,
        pad_token=PAD,
        unk_token=None,
        padding_side="left",
        model_max_length=32768,
        clean_up_tokenization_spaces=False,
    )
    fast.chat_template = QWEN2VL_CHAT_TEMPLATE
    return fast


@lru_cache(maxsize=1)
def _byte_decoder() -> dict[str, int]:
    """Inverse of GPT-2's bytes_to_unicode: byte-level symbol -> byte."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return {chr(c): b for b, c in zip(bs, cs)}


def token_strings(tokenizer) -> list[str | None]:
    """The text each token id stands for, or None for special/added tokens and partial UTF-8 bytes.

    Byte-level BPE vocabularies (Qwen2, the tiny one) are decoded symbol by symbol through the byte map,
    which is fast for 150k tokens; other tokenizers fall back to decoding each id.

    Returns:
        list of length len(tokenizer), indexed by token id.
    """
    n = len(tokenizer)
    special = set(getattr(tokenizer, "all_special_ids", []) or [])
    added = getattr(tokenizer, "added_tokens_decoder", {}) or {}
    special.update(int(i) for i in added)
    out: list[str | None] = [None] * n
    backend = getattr(tokenizer, "backend_tokenizer", None)
    decoder = getattr(backend, "decoder", None)
    is_byte_level = decoder is not None and type(decoder).__name__ == "ByteLevel"
    if is_byte_level:
        bd = _byte_decoder()
        pieces = tokenizer.convert_ids_to_tokens(list(range(n)))
        for i, p in enumerate(pieces):
            if i in special or p is None:
                continue
            try:
                out[i] = bytes(bd[c] for c in p).decode("utf-8")
            except (KeyError, UnicodeDecodeError):
                out[i] = None
        return out
    for i in range(n):
        if i in special:
            continue
        s = tokenizer.decode([i], skip_special_tokens=False, clean_up_tokenization_spaces=False)
        out[i] = None if "\ufffd" in s else s
    return out

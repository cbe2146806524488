"""Write a tiny Llama LM as a GGUF file the way llama.cpp's converter does (the graft tests' source LM).

The model is a seeded random ``LlamaForCausalLM`` with SmolLM2's shape of vocabulary (ChatML tokens
``<|endoftext|>`` / ``<|im_start|>`` / ``<|im_end|>`` at ids 0-2, none of Qwen2-VL's other special tokens)
and a byte-level BPE trained here; q and k are permuted as ``convert_hf_to_gguf.py`` permutes them, so
transformers' GGUF reader has to undo it. Tensors are float32: what the file holds is the model exactly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: The corpus the test tokenizer is trained on: words and digits of the prompts, a few merges deep.
_CORPUS = ['{"0.5 seconds": {"x": 1.2, "y": -0.3, "velocity": 23.4}}', "A car drives at 10 m/s. How far in 3 seconds?",
           "Frame at -3.0 s: the road ahead, a lead vehicle, a curve to the left"] * 4
_CHATML = ("<|endoftext|>", "<|im_start|>", "<|im_end|>")


def tiny_llama(seed: int = 0, vocab_size: int = 300, hidden: int = 64, layers: int = 2, heads: int = 4,
               kv_heads: int = 2, intermediate: int = 128, rope_theta: float = 100000.0, tied: bool = True):
    """A seeded random ``LlamaForCausalLM`` of SmolLM2's layout (GQA, tied embeddings, no biases)."""
    import torch
    from transformers import LlamaConfig, LlamaForCausalLM

    cfg = LlamaConfig(vocab_size=vocab_size, hidden_size=hidden, intermediate_size=intermediate, num_hidden_layers=layers,
                      num_attention_heads=heads, num_key_value_heads=kv_heads, max_position_embeddings=512,
                      rms_norm_eps=1e-5, rope_parameters={"rope_type": "default", "rope_theta": rope_theta},
                      tie_word_embeddings=tied, bos_token_id=1, eos_token_id=2, pad_token_id=2)
    torch.manual_seed(seed)
    model = LlamaForCausalLM(cfg).eval()
    with torch.no_grad():  # random norms too, so a norm left at its init of ones would show
        for name, p in model.named_parameters():
            if name.endswith("norm.weight"):
                p.uniform_(0.5, 1.5)
    return model


def tiny_bpe(vocab_size: int):
    """(tokens in id order, merges as "a b") of a byte-level BPE with the ChatML tokens at ids 0-2."""
    import json

    from tokenizers import Tokenizer, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(_CHATML),
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tok.train_from_iterator(_CORPUS, trainer)
    vocab = tok.get_vocab()
    tokens = sorted(vocab, key=vocab.get)
    assert [vocab[t] for t in tokens] == list(range(len(tokens))) and tokens[:3] == list(_CHATML)
    merges = json.loads(tok.to_str())["model"]["merges"]
    return tokens, [m if isinstance(m, str) else " ".join(m) for m in merges]


def _permute(w: np.ndarray, n_head: int) -> np.ndarray:
    """llama.cpp's q / k layout (convert_hf_to_gguf.py ``LlamaModel.permute``)."""
    return w.reshape(n_head, 2, w.shape[0] // n_head // 2, *w.shape[1:]).swapaxes(1, 2).reshape(w.shape)


def write_llama_gguf(path: Path, seed: int = 0, architecture: str = "llama", leave_out: tuple[str, ...] = (), **dims):
    """Write a tiny Llama (``tiny_llama(seed, **dims)``, its vocabulary ``tiny_bpe``) to ``path`` as GGUF,
    without the GGUF tensors named in ``leave_out`` (a damaged file).

    Returns:
        (the ``LlamaForCausalLM`` written, the tokens in id order)
    """
    import gguf

    tokens, merges = tiny_bpe(dims.pop("vocab_size", 300))
    model = tiny_llama(seed, vocab_size=len(tokens), **dims)
    c = model.config
    w = gguf.GGUFWriter(str(path), architecture)
    w.add_name("tiny test llama")
    w.add_block_count(c.num_hidden_layers)
    w.add_context_length(c.max_position_embeddings)
    w.add_embedding_length(c.hidden_size)
    w.add_feed_forward_length(c.intermediate_size)
    w.add_head_count(c.num_attention_heads)
    w.add_head_count_kv(c.num_key_value_heads)
    w.add_rope_freq_base(c.rope_parameters["rope_theta"])
    w.add_layer_norm_rms_eps(c.rms_norm_eps)
    w.add_vocab_size(c.vocab_size)
    w.add_rope_dimension_count(c.hidden_size // c.num_attention_heads)
    w.add_tokenizer_model("gpt2")
    w.add_tokenizer_pre("smollm")
    w.add_token_list(tokens)
    w.add_token_types([gguf.TokenType.CONTROL if t in _CHATML else gguf.TokenType.NORMAL for t in tokens])
    w.add_token_merges(merges)
    w.add_bos_token_id(1)
    w.add_eos_token_id(2)
    w.add_unk_token_id(0)
    w.add_pad_token_id(2)
    w.add_add_bos_token(False)
    sd = {k: v.detach().numpy().astype(np.float32) for k, v in model.state_dict().items()}
    add_tensor = w.add_tensor
    w.add_tensor = lambda name, data: None if name in leave_out else add_tensor(name, data)
    w.add_tensor("token_embd.weight", sd["model.embed_tokens.weight"])
    for i in range(c.num_hidden_layers):
        p = f"model.layers.{i}."
        w.add_tensor(f"blk.{i}.attn_norm.weight", sd[p + "input_layernorm.weight"])
        w.add_tensor(f"blk.{i}.attn_q.weight", _permute(sd[p + "self_attn.q_proj.weight"], c.num_attention_heads))
        w.add_tensor(f"blk.{i}.attn_k.weight", _permute(sd[p + "self_attn.k_proj.weight"], c.num_key_value_heads))
        w.add_tensor(f"blk.{i}.attn_v.weight", sd[p + "self_attn.v_proj.weight"])
        w.add_tensor(f"blk.{i}.attn_output.weight", sd[p + "self_attn.o_proj.weight"])
        w.add_tensor(f"blk.{i}.ffn_norm.weight", sd[p + "post_attention_layernorm.weight"])
        w.add_tensor(f"blk.{i}.ffn_gate.weight", sd[p + "mlp.gate_proj.weight"])
        w.add_tensor(f"blk.{i}.ffn_up.weight", sd[p + "mlp.up_proj.weight"])
        w.add_tensor(f"blk.{i}.ffn_down.weight", sd[p + "mlp.down_proj.weight"])
    w.add_tensor("output_norm.weight", sd["model.norm.weight"])
    if not c.tie_word_embeddings:
        w.add_tensor("output.weight", sd["lm_head.weight"])
    w.write_header_to_file()
    w.write_kv_data_to_file()
    w.write_tensors_to_file()
    w.close()
    return model, tokens

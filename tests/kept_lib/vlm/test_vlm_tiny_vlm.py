"""The tiny Qwen2-VL: a real Qwen2-VL model and processor, deterministic by seed, loadable like real weights."""

import torch

from kept_lib.vlm.backbone import load_vlm
from kept_lib.vlm.config import VLMConfig
from kept_lib.vlm.tiny_vlm import build_tiny_vlm


def test_tiny_model_is_qwen2vl_and_round_trips(tiny_model_dir, tiny_vlm, tiny_cfg):
    from transformers import Qwen2VLForConditionalGeneration, Qwen2VLProcessor

    model, processor = tiny_vlm
    assert isinstance(model, Qwen2VLForConditionalGeneration) and isinstance(processor, Qwen2VLProcessor)
    assert not model.training and processor.tokenizer.padding_side == "left"
    assert model.config.text_config.hidden_size == tiny_cfg.tiny_hidden_size
    assert model.config.image_token_id == processor.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    assert len(processor.tokenizer) <= model.config.text_config.vocab_size
    for f in ("config.json", "model.safetensors", "tokenizer.json", "processor_config.json", "chat_template.jinja"):
        assert (tiny_model_dir / f).is_file(), f
    # same seed -> same weights (deterministic init), and a reload gives identical logits
    m2, _ = load_vlm(tiny_model_dir, device="cpu", dtype=torch.float32)
    ids = torch.randint(20, len(processor.tokenizer), (2, 12), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        a, b = model(input_ids=ids).logits, m2(input_ids=ids).logits
    assert torch.equal(a, b) and torch.isfinite(a).all()


def test_build_is_deterministic_by_seed(tmp_path):
    cfg = VLMConfig(tiny_hidden_size=32, tiny_intermediate_size=64, tiny_num_layers=1, tiny_vision_embed_dim=32, tiny_vocab_size=600)
    from safetensors.torch import load_file

    a = load_file(build_tiny_vlm(tmp_path / "a", cfg) / "model.safetensors")
    b = load_file(build_tiny_vlm(tmp_path / "b", cfg) / "model.safetensors")
    c = load_file(build_tiny_vlm(tmp_path / "c", cfg.model_copy(update={"seed": 1})) / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a if a[k].ndim == 2)


def test_number_value_features_make_close_values_close():
    import numpy as np
    import pytest

    from kept_lib.vlm.tiny_vlm import number_value_features

    tokens = [None, "12.3", " 12.4", "-", "abc", "40.0", ".7", "-2", "1.2.3", "13.3"]
    ids, feats = number_value_features(tokens, dims=16, scale=1.0)
    assert ids == [1, 2, 5, 6, 7, 9] and feats.shape == (6, 16) and feats.dtype == np.float32
    # each row holds sin/cos pairs of one value: the squared norm is the number of periods
    assert np.allclose((feats**2).sum(1), 8.0, atol=1e-5)
    sim = feats @ feats[0]  # against 12.3
    assert sim[0] > sim[1] > sim[5] > sim[2]  # 12.3 > 12.4 > 13.3 > 40.0
    # a piece of a number gets its own value: ".7" reads as 0.7 and "-2" as -2
    ids_pieces, pieces = number_value_features(["0.7", "-2.0"], dims=16, scale=1.0)
    assert np.allclose(feats[3], pieces[0]) and np.allclose(feats[4], pieces[1])
    with pytest.raises(ValueError, match="even"):
        number_value_features(tokens, dims=15, scale=1.0)


def test_fourier_number_embedding_changes_only_the_number_rows_of_the_tied_embedding(tmp_path):
    from safetensors.torch import load_file

    from kept_lib.vlm.tiny_vlm import number_value_features
    from kept_lib.vlm.tokenizer import token_strings

    cfg = VLMConfig(tiny_hidden_size=32, tiny_intermediate_size=64, tiny_num_layers=1, tiny_vision_embed_dim=32, tiny_vocab_size=600)
    random_dir = build_tiny_vlm(tmp_path / "random", cfg)
    fourier_dir = build_tiny_vlm(tmp_path / "fourier", cfg.model_copy(update={"tiny_number_embedding": "fourier"}))
    a, b = load_file(random_dir / "model.safetensors"), load_file(fourier_dir / "model.safetensors")
    name = next(k for k in a if k.endswith("embed_tokens.weight"))
    assert all(torch.equal(a[k], b[k]) for k in a if k != name)  # only the embedding moved
    model, processor = load_vlm(fourier_dir, device="cpu", dtype=torch.float32)
    assert model.get_output_embeddings().weight.data_ptr() == model.get_input_embeddings().weight.data_ptr()
    ids, feats = number_value_features(token_strings(processor.tokenizer), 16, scale=0.02 * 2**0.5)
    assert len(ids) > 20  # the digits and the commonest numbers of a 600-token vocabulary
    changed = (a[name] != b[name]).any(1).nonzero().flatten().tolist()
    assert changed == ids  # every number row, nothing else
    assert torch.allclose(b[name][ids, :16], torch.from_numpy(feats))
    assert torch.equal(a[name][ids, 16:], b[name][ids, 16:])  # the identity half stays random

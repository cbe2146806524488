"""TFSF encoder: shapes, NCHW Swin stages, frequency branch maths, fast == literal fusion, gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _encoder_helpers import single_torch_thread, tiny_model_config
from pydantic import ValidationError

from kept_lib.video_encoder.config import SwinConfig, TFSFModelConfig, tfsf_model_config_paper
from kept_lib.video_encoder.losses import hard_negative_infonce
from kept_lib.video_encoder.model import FrequencyAttention, TFSFEncoder, _create_tfsf, tfsf_encoder_test

__all__ = ["single_torch_thread"]  # autouse fixture: one torch thread per test


def _randomise_bn(model: torch.nn.Module, gen: torch.Generator) -> None:
    for m in model.modules():
        if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=gen))
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=gen) + 0.5)
            m.weight.data.copy_(torch.randn(m.weight.shape, generator=gen))
            m.bias.data.copy_(torch.randn(m.bias.shape, generator=gen))


@pytest.mark.parametrize("variant", ["full", "spatial_only", "frequency_only"])
def test_output_shapes_and_unit_norm(variant):
    model = _create_tfsf(tiny_model_config(variant=variant), seed=0)
    x = torch.randn(2, 3, 3, 32, 32, generator=torch.Generator().manual_seed(0))  # (B, T, 3, H, W)
    h = model.forward_features(x)
    z = model.forward_head(h)
    assert h.shape == (2, 16)
    assert z.shape == (2, 32)
    assert torch.isfinite(z).all()
    torch.testing.assert_close(z.norm(dim=1), torch.ones(2))
    assert (model.frequency is None) == (variant == "spatial_only")
    assert (model.spatial is None) == (variant == "frequency_only")


def test_swin_stages_are_nchw_with_stage_channels():
    model = tfsf_encoder_test(seed=0)
    maps = model.spatial(torch.randn(5, 3, 32, 32))
    cfg = model.cfg.swin_config
    assert [m.shape for m in maps] == [(5, c, 32 // r, 32 // r) for c, r in zip(cfg.stage_channels, (4, 8, 16, 32))]
    assert model.fuse_conv.in_channels == 1 + sum(cfg.stage_channels) == 1 + 8 + 16 + 32 + 64


def test_swin_tiny_channels():
    cfg = tfsf_model_config_paper()
    assert cfg.swin_config.stage_channels == (96, 192, 384, 768)
    assert cfg.image_size == (224, 224) and cfg.patch_size == 16 and cfg.fused_channels == 64


def test_frequency_branch_matches_brute_force():
    torch.manual_seed(0)
    freq = FrequencyAttention((20, 28), patch_size=8, hidden=12)  # pads 20x28 -> 24x32
    x = torch.randn(2, 3, 20, 28)
    out = freq(x)
    assert out.shape == (2, 1, 20, 28)
    gray = freq.grayscale(x)
    padded = torch.nn.functional.pad(gray, (0, 4, 0, 4), mode="reflect")[:, 0].numpy()  # (2, 24, 32)
    for n in range(2):
        a = np.array([[np.abs(np.fft.fft2(padded[n, i * 8:(i + 1) * 8, j * 8:(j + 1) * 8], norm="ortho")).mean()
                       for j in range(4)] for i in range(3)])  # (3, 4) GAP of the amplitude per patch
        with torch.no_grad():
            w = torch.sigmoid(freq.mlp(torch.tensor(a.reshape(1, -1), dtype=torch.float32))).view(3, 4).numpy()
        expected = padded[n] * np.kron(w, np.ones((8, 8)))  # the weight scales the grayscale patch
        np.testing.assert_allclose(out[n, 0].detach().numpy(), expected[:20, :28], rtol=1e-4, atol=1e-5)
        assert (w > 0).all() and (w < 1).all()


def test_grayscale_is_luminance_of_unnormalised_rgb():
    freq = FrequencyAttention((16, 16), patch_size=8)
    rgb = torch.rand(1, 3, 16, 16)
    x = (rgb - freq.mean) / freq.std
    expected = 0.299 * rgb[:, 0] + 0.587 * rgb[:, 1] + 0.114 * rgb[:, 2]
    torch.testing.assert_close(freq.grayscale(x)[:, 0], expected)


@pytest.mark.parametrize("variant", ["full", "spatial_only", "frequency_only"])
@pytest.mark.parametrize("train_mode", [False, True])
def test_fast_fusion_equals_literal(variant, train_mode):
    gen = torch.Generator().manual_seed(1)
    cfg = tiny_model_config(variant=variant, image_size=(64, 96), patch_size=12)
    model = _create_tfsf(cfg, seed=3)
    _randomise_bn(model, gen)
    with torch.no_grad():
        model.fuse_conv.weight.copy_(torch.randn(model.fuse_conv.weight.shape, generator=gen))
    model.train(train_mode)
    x = torch.randn(2, 3, 3, 64, 96, generator=gen)
    with torch.no_grad():
        maps = model._branches(x.flatten(0, 1))
        fast, literal = model.fuse_fast(maps), model.fuse_literal(maps)
        assert (fast - literal).abs().max() <= 1e-4
        model.fast_fusion = True
        z_fast = model(x)
        model.fast_fusion = False
        z_lit = model(x)
    assert (z_fast - z_lit).abs().max() <= 1e-4


def test_fast_fusion_inference_mode_in_place_path():
    model = tfsf_encoder_test(seed=0).eval()
    x = torch.randn(4, 3, 32, 32)
    with torch.inference_mode():
        maps = model._branches(x)
        assert (model.fuse_fast(maps) - model.fuse_literal(maps)).abs().max() <= 1e-4


@pytest.mark.parametrize("variant", ["full", "spatial_only", "frequency_only"])
def test_every_trainable_parameter_gets_a_gradient(variant):
    # 64 x 64 so that Swin stage 4 is 2 x 2 (a 1 x 1 window's relative-position bias has zero gradient)
    model = _create_tfsf(tiny_model_config(variant=variant, image_size=(64, 64)), seed=0).train()
    gen = torch.Generator().manual_seed(0)
    v1, v2 = torch.randn(2, 4, 3, 3, 64, 64, generator=gen)
    loss = hard_negative_infonce(model(v1), model(v2), temperature=0.07, k=3)["loss"]
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.any())]
    assert not missing, missing
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())


def test_param_groups_split_head_from_encoder():
    model = tfsf_encoder_test(seed=0)
    enc, head = model.param_groups()
    assert {id(p) for p in head} == {id(p) for p in model.head.parameters()}
    assert len(enc) + len(head) == len(list(model.parameters()))


def test_seeded_init_is_deterministic():
    a, b = tfsf_encoder_test(seed=7), tfsf_encoder_test(seed=7)
    for (na, pa), (_, pb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(pa, pb), na
    c = tfsf_encoder_test(seed=8)
    assert not torch.equal(a.fuse_conv.weight, c.fuse_conv.weight)


def test_temporal_order_matters_and_fewer_frames_allowed():
    model = tfsf_encoder_test(seed=0).eval()
    h = torch.randn(1, 3, 16)
    with torch.no_grad():
        a = model.forward_temporal(h)
        b = model.forward_temporal(h.flip(1))
        assert not torch.allclose(a, b)
        assert model.forward_temporal(h[:, :2]).shape == (1, 16)
        with pytest.raises(ValueError, match="frames"):
            model.forward_temporal(torch.randn(1, 4, 16))


def test_wrong_image_size_raises():
    with pytest.raises(ValueError, match="expects"):
        tfsf_encoder_test(seed=0)(torch.randn(1, 3, 3, 64, 64))


def test_pretrained_swin_from_local_safetensors(tmp_path):
    from safetensors.torch import save_file
    from timm.models.swin_transformer import SwinTransformer

    cfg = tiny_model_config()
    s = cfg.swin_config
    torch.manual_seed(5)
    src = SwinTransformer(img_size=(32, 32), embed_dim=s.embed_dim, depths=s.depths, num_heads=s.num_heads,
                          window_size=s.window_size, num_classes=10)
    path = tmp_path / "swin.safetensors"
    save_file({k: v.contiguous() for k, v in src.state_dict().items()}, str(path))
    model = TFSFEncoder(tiny_model_config(pretrained_swin_path=str(path)))
    for k, v in model.spatial.swin.state_dict().items():
        torch.testing.assert_close(v, src.state_dict()[k], msg=k)
    with pytest.raises(FileNotFoundError):
        TFSFEncoder(tiny_model_config(pretrained_swin_path=str(tmp_path / "absent.safetensors")))


@pytest.mark.parametrize("bad, match", [
    (dict(image_size=(50, 64)), "image_size"),
    (dict(temporal_heads=3), "temporal_heads"),
    (dict(pretrained_swin_path="swin.pth"), "pretrained_swin_path"),
    (dict(extra_field=1), "extra"),
])
def test_model_config_rejects_bad_values(bad, match):
    with pytest.raises(ValidationError, match=match):
        TFSFModelConfig(**bad)


def test_swin_config_heads_must_divide():
    with pytest.raises(ValidationError, match="num_heads"):
        SwinConfig(embed_dim=10, num_heads=(3, 1, 1, 1))

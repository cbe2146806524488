"""TFSF: the Temporal Frequency-Spatial Fusion encoder of KEPT (paper §3.1, eqs. 1-15, 17).

Per frame: a frequency branch (luminance -> P x P patches -> per-patch 2D FFT amplitude -> GAP -> MLP ->
sigmoid -> one weight per patch that scales the grayscale patch -> folded back to 1 x H x W) and a spatial
branch (the four stages of a timm Swin Transformer, NCHW, bilinearly upsampled to H x W) are concatenated
and fused by a 1x1 conv + BN + ReLU to C' channels, then globally averaged. A learned CLS token and
positional embeddings over T + 1 tokens feed an L-layer transformer encoder; the CLS output is the clip
feature h (C' = d = 64); a three-layer projection head maps it to the 128-d unit embedding z.

Fast fusion: 1x1 conv and bilinear upsampling are both linear and act on different axes, so
``conv(upsample(concat(X_f, X_1..X_4)))`` equals ``W_f X_f + sum_l upsample(W_l X_l)`` where ``W_l`` is
the conv's slice for stage l, applied at the stage's native resolution. The fast path never builds the
(C + 1) x H x W tensor; the literal path (``fast_fusion=False``) is kept to check it.

File order follows timm: blocks -> model -> ``_create_tfsf`` -> named variants.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from kept_lib.video_encoder.config import SwinConfig, TFSFModelConfig

log = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
LUMA = (0.299, 0.587, 0.114)  # eq. 1


# --------------------------------------------------------------------------------------------- blocks


class FrequencyAttention(nn.Module):
    """Frequency branch (eqs. 1-6): per-patch FFT amplitude -> one sigmoid weight per patch -> weighted gray.

    Args:
        image_size: (H, W) of the input frames.
        patch_size: P; frames are reflect-padded to a multiple of P and cropped back after folding.
        hidden: hidden width of the MLP N_p -> hidden -> N_p.
    """

    def __init__(self, image_size: tuple[int, int], patch_size: int = 16, hidden: int = 256):
        super().__init__()
        self.image_size = tuple(image_size)
        self.patch_size = patch_size
        h, w = self.image_size
        self.grid = (-(-h // patch_size), -(-w // patch_size))  # (nh, nw), ceil
        n_patches = self.grid[0] * self.grid[1]  # N_p
        self.mlp = nn.Sequential(nn.Linear(n_patches, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, n_patches))
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("luma", torch.tensor(LUMA).view(1, 3, 1, 1), persistent=False)

    def grayscale(self, x: torch.Tensor) -> torch.Tensor:
        """ImageNet-normalised RGB (N, 3, H, W) -> luminance in [0, 1] (N, 1, H, W), eq. 1."""
        rgb = x * self.std + self.mean
        return (rgb * self.luma).sum(dim=1, keepdim=True)

    def patch_weights(self, gray: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Padded grayscale (N, 1, Hp, Wp) -> (patches (N, nh, nw, P, P), weights w_f (N, nh, nw))."""
        n = gray.shape[0]
        p = self.patch_size
        nh, nw = self.grid
        patches = gray.view(n, nh, p, nw, p).permute(0, 1, 3, 2, 4)  # (N, nh, nw, P, P), X_patch
        amp = torch.fft.fft2(patches, norm="ortho").abs()  # (N, nh, nw, P, P), eqs. 2-3
        a = amp.mean(dim=(-2, -1)).reshape(n, nh * nw)  # (N, N_p), eq. 4
        w = torch.sigmoid(self.mlp(a)).view(n, nh, nw)  # (N, nh, nw), eq. 5
        return patches, w

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """ImageNet-normalised RGB (N, 3, H, W) -> frequency-attended image X_f (N, 1, H, W)."""
        n, _, h, w = x.shape
        p = self.patch_size
        nh, nw = self.grid
        gray = self.grayscale(x)  # (N, 1, H, W)
        pad_h, pad_w = nh * p - h, nw * p - w
        if pad_h or pad_w:
            mode = "reflect" if pad_h < h and pad_w < w else "replicate"
            gray = F.pad(gray, (0, pad_w, 0, pad_h), mode=mode)  # (N, 1, Hp, Wp)
        patches, weights = self.patch_weights(gray)
        weighted = patches * weights[..., None, None]  # (N, nh, nw, P, P), eq. 6: scales the gray patch
        folded = weighted.permute(0, 1, 3, 2, 4).reshape(n, 1, nh * p, nw * p)  # fold back
        return folded[:, :, :h, :w]  # (N, 1, H, W)


class SwinPyramid(nn.Module):
    """The four stages of a timm Swin Transformer as NCHW feature maps (eq. 7).

    timm's Swin runs channels-last internally (``forward_features`` returns (N, H/32, W/32, C4));
    ``forward_intermediates`` permutes each stage output to NCHW. The final LayerNorm is applied to the
    last stage (as ``forward_features`` does), so every Swin parameter is used.
    """

    def __init__(self, cfg: SwinConfig, image_size: tuple[int, int], pretrained_path: str | None = None):
        super().__init__()
        from timm.models.swin_transformer import SwinTransformer

        self.swin = SwinTransformer(
            img_size=tuple(image_size),
            patch_size=cfg.patch_size,
            in_chans=3,
            num_classes=0,  # no classifier
            embed_dim=cfg.embed_dim,
            depths=cfg.depths,
            num_heads=cfg.num_heads,
            window_size=cfg.window_size,
            drop_path_rate=cfg.drop_path_rate,
            strict_img_size=True,
        )
        self.channels = cfg.stage_channels  # (C1, C2, C3, C4)
        if pretrained_path is not None:
            load_swin_weights(self.swin, Path(pretrained_path))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(N, 3, H, W) -> [(N, C_l, H / (4 * 2**(l-1)), W / (4 * 2**(l-1))) for l = 1..4]."""
        return self.swin.forward_intermediates(x, norm=True, output_fmt="NCHW", intermediates_only=True)


def load_swin_weights(swin: nn.Module, path: Path) -> None:
    """Load timm Swin weights from a local .safetensors file (never downloads; no pickle).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file's tensors do not fit the configured Swin.
    """
    from safetensors.torch import load_file
    from timm.models.swin_transformer import checkpoint_filter_fn

    if not path.is_file():
        raise FileNotFoundError(f"pretrained_swin_path {path} does not exist (weights are never downloaded)")
    state = load_file(str(path))
    state = checkpoint_filter_fn(state, swin)  # resizes relative-position tables, renames old layouts
    state = {k: v for k, v in state.items() if not k.startswith("head.")}
    missing, unexpected = swin.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith("head.")]
    if missing or unexpected:
        raise ValueError(f"pretrained_swin_path {path}: missing {missing[:5]}, unexpected {unexpected[:5]}")
    log.info("loaded Swin weights from %s (%d tensors)", path, len(state))


class ProjectionHead(nn.Module):
    """Three-layer projection head G_phi (eq. 17): (Linear, BN, ReLU) x 2 -> Linear; (N, d) -> (N, m)."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden), nn.BatchNorm1d(hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden), nn.BatchNorm1d(hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, out_dim),
        )

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.net(h)


class TemporalEncoder(nn.Module):
    """CLS token + positional embeddings over T + 1 tokens + L-layer transformer (eqs. 13-15).

    Pre-norm layers with a final LayerNorm (the paper does not say; pre-norm trains stably from scratch).
    """

    def __init__(self, dim: int, frames: int, layers: int, heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.frames = frames
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))  # h_cls
        self.pos_embed = nn.Parameter(torch.zeros(1, frames + 1, dim))  # P_pos
        nn.init.trunc_normal_(self.cls_token, std=0.02)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        layer = nn.TransformerEncoderLayer(
            d_model=dim, nhead=heads, dim_feedforward=int(dim * mlp_ratio), dropout=dropout, activation="gelu",
            batch_first=True, norm_first=True,
        )
        self.encoder = nn.TransformerEncoder(layer, num_layers=layers, norm=nn.LayerNorm(dim),
                                             enable_nested_tensor=False)

    def forward(self, h_seq: torch.Tensor) -> torch.Tensor:
        """(B, T, C') frame features -> (B, C') clip feature h_TFSF (the CLS output)."""
        b, t, _ = h_seq.shape
        if t > self.frames:
            raise ValueError(f"clip has {t} frames, the encoder was built for at most {self.frames}")
        tokens = torch.cat([self.cls_token.expand(b, -1, -1), h_seq], dim=1)  # (B, T + 1, C')
        tokens = tokens + self.pos_embed[:, : t + 1]
        return self.encoder(tokens)[:, 0]  # (B, C')


def _interp_matrix(src: int, dst: int, like: torch.Tensor) -> torch.Tensor:
    """(dst, src) matrix A with ``A @ v`` = 1-D bilinear resize of v, as F.interpolate(align_corners=False)."""
    key = (src, dst, like.device, like.dtype)
    a = _INTERP_CACHE.get(key)
    if a is None:
        # Built outside inference mode so the cached constant can also serve autograd (training) later.
        with torch.inference_mode(False):
            a = _build_interp_matrix(src, dst).to(device=like.device, dtype=like.dtype)
        _INTERP_CACHE[key] = a
    return a


def _build_interp_matrix(src: int, dst: int) -> torch.Tensor:
    pos = ((torch.arange(dst, dtype=torch.float64) + 0.5) * (src / dst) - 0.5).clamp(min=0.0)
    i0 = pos.floor().long().clamp(max=src - 1)
    i1 = (i0 + 1).clamp(max=src - 1)
    lam = pos - i0
    a = torch.zeros(dst, src, dtype=torch.float64)
    rows = torch.arange(dst)
    a.index_put_((rows, i0), 1.0 - lam, accumulate=True)
    a.index_put_((rows, i1), lam, accumulate=True)
    return a


_INTERP_CACHE: dict[tuple, torch.Tensor] = {}


# ---------------------------------------------------------------------------------------------- model


class TFSFEncoder(nn.Module):
    """The TFSF encoder E_theta with its projection head G_phi.

    ``forward_features``: (B, T, 3, H, W) ImageNet-normalised clip -> h (B, C').
    ``forward_head``: h -> z (B, m), L2-normalised.
    ``forward``: both.

    Args:
        cfg: the model config; ``cfg.variant`` picks the branches (full / spatial_only / frequency_only)
            and ``cfg.fast_fusion`` the fusion path.
    """

    def __init__(self, cfg: TFSFModelConfig):
        super().__init__()
        self.cfg = cfg
        self.image_size = tuple(cfg.image_size)
        self.fast_fusion = cfg.fast_fusion
        use_freq = cfg.variant in ("full", "frequency_only")
        use_spatial = cfg.variant in ("full", "spatial_only")
        self.frequency = FrequencyAttention(self.image_size, cfg.patch_size, cfg.freq_hidden) if use_freq else None
        self.spatial = (SwinPyramid(cfg.swin_config, self.image_size, cfg.pretrained_swin_path)
                        if use_spatial else None)
        spatial_channels = list(self.spatial.channels) if self.spatial is not None else []
        # input channel slices of the fusion conv, in concat order [X_f; X_1; ...; X_4] (eq. 9)
        self.fusion_splits = ([1] if use_freq else []) + spatial_channels
        self.fuse_conv = nn.Conv2d(sum(self.fusion_splits), cfg.fused_channels, kernel_size=1, bias=False)
        self.fuse_bn = nn.BatchNorm2d(cfg.fused_channels)
        self.temporal = TemporalEncoder(cfg.fused_channels, cfg.frames, cfg.temporal_layers, cfg.temporal_heads,
                                        cfg.temporal_mlp_ratio, cfg.temporal_dropout)
        self.head = ProjectionHead(cfg.fused_channels, cfg.head_hidden, cfg.embed_dim)
        self.num_features = cfg.fused_channels  # d
        self.embed_dim = cfg.embed_dim  # m

    # ---- per-frame fusion (eqs. 7-11)

    def _branches(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(N, 3, H, W) -> [X_f (N, 1, H, W)] + [X_l (N, C_l, h_l, w_l) for the four Swin stages]."""
        maps = []
        if self.frequency is not None:
            maps.append(self.frequency(x))
        if self.spatial is not None:
            maps.extend(self.spatial(x))
        return maps

    def fuse_literal(self, maps: list[torch.Tensor]) -> torch.Tensor:
        """Eqs. 8-10 as written: upsample every map to H x W, concat, 1x1 conv. -> (N, C', H, W) pre-BN."""
        up = [m if m.shape[-2:] == self.image_size else
              F.interpolate(m, size=self.image_size, mode="bilinear", align_corners=False) for m in maps]
        return self.fuse_conv(torch.cat(up, dim=1))  # (N, C'+..., H, W) -> (N, C', H, W)

    def fuse_fast(self, maps: list[torch.Tensor]) -> torch.Tensor:
        """Same value as ``fuse_literal`` without the (C + 1) x H x W tensor.

        Each map gets its own slice ``W_l`` of the 1x1 conv at its native resolution (N, C', h_l, w_l). Bilinear
        upsampling is separable, ``up(Y) = A_h Y A_w^T`` with fixed interpolation matrices (exactly
        F.interpolate's align_corners=False weights), so the upsampled sum over the Swin stages is one matmul:
        ``[A_h^1 .. A_h^4] @ cat_l(Y_l A_w^lT)``, written once at H x W. The frequency term (already at H x W)
        is added as ``W_f * X_f``.
        """
        weights = torch.split(self.fuse_conv.weight, self.fusion_splits, dim=1)  # [(C', C_l, 1, 1)]
        full, low = [], []  # (map, weight) at H x W, and below it
        for m, w in zip(maps, weights):
            (full if m.shape[-2:] == self.image_size else low).append((m, w))
        out = None
        if low:
            h, w_ = self.image_size
            rows = [F.conv2d(m, w) @ _interp_matrix(m.shape[-1], w_, m).T for m, w in low]  # (N, C', h_l, W)
            a_h = torch.cat([_interp_matrix(m.shape[-2], h, m) for m, _ in low], dim=1)  # (H, sum h_l)
            out = a_h @ torch.cat(rows, dim=2)  # (N, C', H, W)
        for m, w in full:
            y = m * w.view(1, -1, 1, 1) if m.shape[1] == 1 else F.conv2d(m, w)  # (N, C', H, W)
            out = y if out is None else out.add_(y) if not torch.is_grad_enabled() else out + y
        return out

    def forward_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) independent frames -> (N, C') per-frame features h_t (eq. 11)."""
        if tuple(frames.shape[-2:]) != self.image_size:
            raise ValueError(f"frames are {tuple(frames.shape[-2:])}, the encoder expects {self.image_size}")
        maps = self._branches(frames)
        fused = self.fuse_fast(maps) if self.fast_fusion else self.fuse_literal(maps)  # (N, C', H, W)
        return F.relu(self.fuse_bn(fused)).mean(dim=(-2, -1))  # (N, C')

    def forward_temporal(self, h_seq: torch.Tensor) -> torch.Tensor:
        """(B, T, C') frame features -> (B, C') clip feature h."""
        return self.temporal(h_seq)

    def forward_features(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, 3, H, W) clip -> (B, C') clip feature h_TFSF (eq. 15)."""
        b, t = x.shape[:2]
        h = self.forward_frames(x.flatten(0, 1))  # (B*T, C')
        return self.forward_temporal(h.view(b, t, -1))  # (B, C')

    def forward_head(self, h: torch.Tensor) -> torch.Tensor:
        """(B, C') -> (B, m) L2-normalised embedding z (eq. 17)."""
        return F.normalize(self.head(h), dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, 3, H, W) -> (B, m) L2-normalised embedding."""
        return self.forward_head(self.forward_features(x))

    def param_groups(self) -> tuple[list[nn.Parameter], list[nn.Parameter]]:
        """(encoder parameters theta, projection-head parameters phi), for the two AdamW learning rates."""
        head = [p for p in self.head.parameters() if p.requires_grad]
        head_ids = {id(p) for p in head}
        enc = [p for p in self.parameters() if p.requires_grad and id(p) not in head_ids]
        return enc, head


# --------------------------------------------------------------------------------------------- create


def _create_tfsf(cfg: TFSFModelConfig, seed: int | None = None) -> TFSFEncoder:
    """Build a TFSF encoder from its config (random init; ``seed`` makes it deterministic)."""
    if seed is None:
        return TFSFEncoder(cfg)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return TFSFEncoder(cfg)


def tfsf_encoder(*, variant: str = "full", swin: str | SwinConfig = "demo", image_size=(64, 64),
                 patch_size: int = 8, fused_channels: int = 32, temporal_layers: int = 4, temporal_heads: int = 4,
                 frames: int = 7, embed_dim: int = 128, fast_fusion: bool = True,
                 pretrained_swin_path: str | None = None, seed: int | None = None, **kwargs) -> TFSFEncoder:
    """Generic builder: every dimension explicit (see TFSFModelConfig for the meaning; defaults = its defaults)."""
    cfg = TFSFModelConfig(variant=variant, swin=swin, image_size=image_size, patch_size=patch_size,
                          fused_channels=fused_channels, temporal_layers=temporal_layers,
                          temporal_heads=temporal_heads, frames=frames, embed_dim=embed_dim,
                          fast_fusion=fast_fusion, pretrained_swin_path=pretrained_swin_path, **kwargs)
    return _create_tfsf(cfg, seed)


def tfsf_encoder_swin_tiny(**kwargs) -> TFSFEncoder:
    """The paper's encoder: Swin-T (swin_tiny_patch4_window7_224 layout) at 224 x 224, 7 frames."""
    return tfsf_encoder(**{"swin": "tiny", "image_size": (224, 224), "patch_size": 16, "fused_channels": 64,
                           "temporal_heads": 8, "temporal_dropout": 0.1, **kwargs})


def tfsf_encoder_test(**kwargs) -> TFSFEncoder:
    """The smallest encoder for unit tests: 32 x 32 frames, tiny Swin, C' = 16, one temporal layer."""
    return tfsf_encoder(**{"swin": "test", "image_size": (32, 32), "patch_size": 8, "fused_channels": 16,
                           "temporal_layers": 1, "temporal_heads": 2, "frames": 3, "embed_dim": 32,
                           "freq_hidden": 16, "head_hidden": 32, **kwargs})

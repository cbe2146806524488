"""Clip data for the TFSF encoder: frame loading, clip-consistent augmentation, deterministic preprocessing.

A clip is the 7 CAM_FRONT frames of one row of a clips Parquet file (``front_paths``, oldest first,
relative to the dataroot). Training draws two views per clip (paper eq. 16); each view's random parameters
(resized crop, horizontal flip, colour jitter, Gaussian blur) are drawn **once** (:func:`sample_view_params`)
and applied to all frames of the clip alike (:func:`apply_view`), so the temporal cues between frames
survive augmentation (the reference code draws them per frame). Embedding uses the deterministic
:func:`preprocess_frame`: resize to the encoder's size, ImageNet normalisation (paper §3.3).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
import torchvision.transforms.v2.functional as TF
from PIL import Image

from kept_lib.caching import MIB, LRUCache
from kept_lib.dataset.paths import RootedPaths
from kept_lib.engine.run_config import CacheBudget
from kept_lib.engine.stage_api import StageInputError
from kept_lib.training.loader import prepared
from kept_lib.video_encoder.config import AugmentConfig
from kept_lib.video_encoder.model import IMAGENET_MEAN, IMAGENET_STD

REQUIRED_COLUMNS = ("clip_id", "scene_name", "front_paths")


def check_clips(clips: pd.DataFrame, frames: int, name: str = "clips") -> None:
    """Raise StageInputError unless ``clips`` has the columns and frame count the encoder needs."""
    missing = [c for c in REQUIRED_COLUMNS if c not in clips.columns]
    if missing:
        raise StageInputError(f"{name}: missing column(s) {missing}; has {list(clips.columns)}")
    bad = [cid for cid, paths in zip(clips["clip_id"], clips["front_paths"]) if len(paths) != frames]
    if bad:
        raise StageInputError(f"{name}: front_paths must hold {frames} frames; clip {bad[0]!r} (and "
                              f"{len(bad) - 1} more) does not")


# -------------------------------------------------------------------------------------- frame loading


def load_frame(path: Path, size: tuple[int, int]) -> torch.Tensor:
    """Decode an image and resize it (aspect squashed, bilinear) to ``size`` = (H, W) -> uint8 (3, H, W)."""
    try:
        with Image.open(path) as im:
            im.draft("RGB", (size[1], size[0]))  # JPEG: decode at a reduced scale when much larger
            im = im.convert("RGB").resize((size[1], size[0]), Image.BILINEAR)
            arr = np.asarray(im, dtype=np.uint8)
    except FileNotFoundError:
        raise StageInputError(f"frame {path} does not exist") from None
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        raise StageInputError(f"frame {path} is not a readable image (corrupt or truncated?): {e}") from None
    return torch.from_numpy(arr.copy()).permute(2, 0, 1)  # (3, H, W)


def normalize(frames: torch.Tensor) -> torch.Tensor:
    """uint8 or [0, 1] float (..., 3, H, W) -> ImageNet-normalised float32."""
    x = frames.float() / 255.0 if frames.dtype == torch.uint8 else frames.float()
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    return (x - mean) / std


def preprocess_frame(path: Path, size: tuple[int, int]) -> torch.Tensor:
    """Deterministic embedding preprocessing of one frame -> float32 (3, H, W), ImageNet-normalised."""
    return normalize(load_frame(path, size))


class FrameCache:
    """Decoded frames by path, least-recently-used within ``max_bytes`` (clips overlap: a stride-1 clip shares 6
    of its 7 frames with the next, so a frame is decoded once while it stays in the budget).

    Each frame holds ``3 * H * W`` bytes (336x336, the paper's 224 x ``load_scale`` 1.5: 0.32 MiB), so the
    default ``run.cache_mib.frames`` (1024 MiB) keeps ~3,100 of them; docs/data-path.md sizes it for nuScenes.
    """

    def __init__(self, dataroot: Path, size: tuple[int, int], max_bytes: int = CacheBudget().frames * MIB):
        self.dataroot = Path(dataroot)
        self.rooted = RootedPaths(dataroot)
        self.size = size
        self.frames: LRUCache[str, torch.Tensor] = LRUCache(max_bytes=max_bytes)

    def get(self, rel: str) -> torch.Tensor:
        """uint8 (3, H, W) of the frame ``rel`` (relative to the dataroot)."""
        return self.frames.get_or_compute(
            rel, lambda: load_frame(self.rooted.join(rel, "clip field front_paths"), self.size))

    def clip(self, paths: Sequence[str]) -> torch.Tensor:
        """uint8 (T, 3, H, W) of a clip's frames, oldest first."""
        return torch.stack([self.get(p) for p in paths])


# ------------------------------------------------------------------------------------- augmentation


@dataclass(frozen=True)
class ViewParams:
    """The random parameters of one augmented view, shared by all frames of the clip."""

    crop: tuple[int, int, int, int]  # (top, left, height, width) in source pixels
    flip: bool  # horizontal flip
    jitter_order: tuple[int, ...] | None  # order of (brightness, contrast, saturation, hue); None = no jitter
    jitter: tuple[float, float, float, float]  # brightness, contrast, saturation factors and hue shift
    blur_sigma: float | None  # Gaussian blur sigma in output pixels; None = no blur


def sample_view_params(rng: np.random.Generator, src_size: tuple[int, int], cfg: AugmentConfig) -> ViewParams:
    """Draw one view's parameters (torchvision RandomResizedCrop / ColorJitter semantics) from ``rng``."""
    h, w = src_size
    area = h * w
    crop = (0, 0, h, w)
    log_ratio = (math.log(cfg.crop_ratio[0]), math.log(cfg.crop_ratio[1]))
    for _ in range(10):
        target = area * rng.uniform(*cfg.crop_scale)
        ratio = math.exp(rng.uniform(*log_ratio))
        cw = int(round(math.sqrt(target * ratio)))
        ch = int(round(math.sqrt(target / ratio)))
        if 0 < cw <= w and 0 < ch <= h:
            crop = (int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1)), ch, cw)
            break
    flip = bool(rng.random() < cfg.hflip_p)
    jitter_order, jitter = None, (1.0, 1.0, 1.0, 0.0)
    if rng.random() < cfg.jitter_p:
        jitter_order = tuple(int(i) for i in rng.permutation(4))
        jitter = (float(rng.uniform(max(0.0, 1 - cfg.brightness), 1 + cfg.brightness)),
                  float(rng.uniform(max(0.0, 1 - cfg.contrast), 1 + cfg.contrast)),
                  float(rng.uniform(max(0.0, 1 - cfg.saturation), 1 + cfg.saturation)),
                  float(rng.uniform(-cfg.hue, cfg.hue)))
    blur_sigma = float(rng.uniform(*cfg.blur_sigma)) if rng.random() < cfg.blur_p else None
    return ViewParams(crop=crop, flip=flip, jitter_order=jitter_order, jitter=jitter, blur_sigma=blur_sigma)


def apply_view(frames: torch.Tensor, params: ViewParams, out_size: tuple[int, int]) -> torch.Tensor:
    """Apply one view's parameters to every frame alike.

    Args:
        frames: uint8 (T, 3, h, w) source frames.
        params: from :func:`sample_view_params` (drawn once for the whole clip).
        out_size: (H, W) of the encoder.

    Returns:
        float32 (T, 3, H, W), ImageNet-normalised.
    """
    x = frames.float() / 255.0  # (T, 3, h, w)
    top, left, ch, cw = params.crop
    x = TF.resized_crop(x, top, left, ch, cw, list(out_size), antialias=True)  # (T, 3, H, W)
    if params.flip:
        x = TF.horizontal_flip(x)
    if params.jitter_order is not None:
        b, c, s, hue = params.jitter
        ops = (lambda t: TF.adjust_brightness(t, b), lambda t: TF.adjust_contrast(t, c),
               lambda t: TF.adjust_saturation(t, s), lambda t: TF.adjust_hue(t, hue))
        for i in params.jitter_order:
            x = ops[i](x)
    if params.blur_sigma is not None:
        k = 2 * math.ceil(3 * params.blur_sigma) + 1
        k = min(k, 2 * ((min(out_size) - 1) // 2) + 1)
        x = TF.gaussian_blur(x, [k, k], [params.blur_sigma, params.blur_sigma])
    return normalize(x.clamp(0.0, 1.0))


# -------------------------------------------------------------------------------------------- dataset


def scene_codes_and_times(clips: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Per clip: an integer scene id (order of first appearance) and the keyframe index of its t0.

    The index is the rank of ``t0_timestamp`` among the scene's clips (order within the scene when the column
    is absent); stride-1 clips of one scene get 0, 1, 2, ... -- the unit of the false-negative window.
    """
    names = clips["scene_name"].astype(str).to_numpy()
    _, first = np.unique(names, return_index=True)
    order = {names[i]: c for c, i in enumerate(sorted(first))}
    codes = np.array([order[n] for n in names], dtype=np.int64)
    key = clips["t0_timestamp"].to_numpy() if "t0_timestamp" in clips.columns else np.arange(len(clips))
    times = (pd.DataFrame({"g": codes, "k": key}).groupby("g")["k"].rank(method="first").to_numpy() - 1)
    return codes, times.astype(np.int64)


def scene_diverse_order(codes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A permutation in which consecutive clips come from different scenes as far as the counts allow.

    Clips are shuffled within each scene; then rounds take one clip from every scene that has clips left
    (scene order reshuffled per round), so a batch of B <= n_scenes consecutive clips rarely repeats a scene.
    """
    queues = {g: list(rng.permutation(np.flatnonzero(codes == g))) for g in np.unique(codes)}
    out: list[int] = []
    while queues:
        live = list(queues)
        for g in (live[i] for i in rng.permutation(len(live))):
            out.append(int(queues[g].pop()))
            if not queues[g]:
                del queues[g]
    return np.asarray(out, dtype=np.int64)


class ClipViews:
    """Two clip-consistent augmented views per clip, deterministic in (seed, epoch, index).

    Args:
        clips: a clips table (``front_paths`` relative to ``dataroot``).
        dataroot: the dataset root.
        image_size: (H, W) of the encoder.
        augment: augmentation config; frames are decoded once at ``augment.load_scale`` x ``image_size``.
        seed: base seed.
        cache_bytes: the byte bound of the decoded frames (``FrameCache``; ``run.cache_mib.frames``).
    """

    def __init__(self, clips: pd.DataFrame, dataroot: Path, image_size: tuple[int, int], augment: AugmentConfig,
                 seed: int = 0, cache_bytes: int = CacheBudget().frames * MIB):
        self.paths = [list(p) for p in clips["front_paths"]]
        self.clip_ids = list(clips["clip_id"])
        codes, times = scene_codes_and_times(clips)
        self.scene_codes = torch.from_numpy(codes)  # (N,) scene id per clip (false-negative mask)
        self.times = torch.from_numpy(times)  # (N,) keyframe index of each clip's t0 within its scene
        self.image_size = tuple(image_size)
        self.augment = augment
        self.seed = seed
        src = (int(round(image_size[0] * augment.load_scale)), int(round(image_size[1] * augment.load_scale)))
        self.cache = FrameCache(dataroot, src, cache_bytes)

    def __len__(self) -> int:
        return len(self.paths)

    def view_params(self, index: int, epoch: int) -> tuple[ViewParams, ViewParams]:
        """The two views' parameters of clip ``index`` in ``epoch`` (drawn once per view)."""
        rng = np.random.default_rng([self.seed, epoch, index])
        return (sample_view_params(rng, self.cache.size, self.augment),
                sample_view_params(rng, self.cache.size, self.augment))

    def views(self, index: int, epoch: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(view 1, view 2), each float32 (T, 3, H, W)."""
        frames = self.cache.clip(self.paths[index])  # (T, 3, h, w) uint8
        p1, p2 = self.view_params(index, epoch)
        return apply_view(frames, p1, self.image_size), apply_view(frames, p2, self.image_size)

    def order(self, epoch: int, shuffle: bool, sampler: str = "random") -> np.ndarray:
        """Clip order of an epoch: identity, a seeded permutation, or a seeded scene-diverse permutation."""
        if not shuffle:
            return np.arange(len(self))
        rng = np.random.default_rng([self.seed, epoch, 10**6])
        if sampler == "scene_diverse":
            return scene_diverse_order(self.scene_codes.numpy(), rng)
        if sampler != "random":
            raise ValueError(f"sampler must be 'random' or 'scene_diverse', got {sampler!r}")
        return rng.permutation(len(self))

    def batch(self, idx: Sequence[int], epoch: int, with_index: bool = False) -> tuple[torch.Tensor, ...]:
        """(v1 (B, T, 3, H, W), v2 (B, T, 3, H, W)) of the clips ``idx``, plus ``idx`` (B,) when ``with_index``."""
        pairs = [self.views(int(i), epoch) for i in idx]
        out = (torch.stack([p[0] for p in pairs]), torch.stack([p[1] for p in pairs]))
        return (*out, torch.as_tensor(np.asarray(idx), dtype=torch.long)) if with_index else out

    def batches(self, batch_size: int, epoch: int, shuffle: bool, drop_last: bool, sampler: str = "random",
                with_index: bool = False, skip: int = 0, workers: int = 0) -> Iterator[tuple[torch.Tensor, ...]]:
        """Yield (v1 (B, T, 3, H, W), v2 (B, T, 3, H, W)) mini-batches, plus the clip indices (B,) when
        ``with_index`` (for the scene ids / times of the false-negative mask), from batch ``skip`` on.

        ``workers`` > 0 decodes and augments them in that many loader processes (``run.loader_workers``;
        ``kept_lib.training.loader.prepared``): the same batches in the same order (tested), each worker with its
        own copy of this object's frame cache for the epoch.
        """
        order = self.order(epoch, shuffle, sampler)
        stop = len(order) - (len(order) % batch_size if drop_last else 0)
        chunks = [order[start:start + batch_size] for start in range(0, stop, batch_size)][skip:]
        yield from prepared(functools.partial(self.batch, epoch=epoch, with_index=with_index), chunks, workers)

    def num_batches(self, batch_size: int, drop_last: bool) -> int:
        return len(self) // batch_size if drop_last else -(-len(self) // batch_size)

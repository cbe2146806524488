"""Prompts: one builder for training and inference (paper §3.5; structure from reference notes §3).

A conversation is, in Hugging Face chat format:

1. ``system``: the role, the inputs, the planning considerations and the output contract; with K > 0 it
   also says that K reference scenes come first and are to be compared with the target.
2. per reference scene (exemplar) a few-shot pair: a ``user`` message with its 7 front frames (each
   introduced by its time offset, as real image inputs), its past states, the t0 speed and ego-status block and the
   navigation line when the input protocol has them (``VLMConfig.input_protocol``), and the same request as the target's, then an ``assistant`` message
   holding **its ground-truth future in the contract format**. The turns alternate user/assistant after
   the system turn, the layout LLaMA-Factory's sharegpt converter requires (``to_sharegpt``); training
   supervises only the last assistant turn (our ``SFTEncoder``: labels -100 on every earlier token;
   LLaMA-Factory: ``mask_history: true``).
3. one ``user`` message for the target scene, ending with the request.
4. (training only, ``with_answer=True``) the final ``assistant`` message: the target's future, contract format.

Images are PIL images placed in ``{"type": "image", "image": img}`` items; the chat template turns each
into ``<|vision_start|><|image_pad|><|vision_end|>`` and the processor expands the pad to one token per
visual token, so no literal placeholder text ever reaches the model. Every image is resized to the one
``VLMConfig.image_size`` before the processor (training and inference alike).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from PIL import Image

from kept_lib.caching import LRUCache
from kept_lib.stage_api import StageInputError
from kept_lib.vlm.contract import KMH_PER_MPS, format_trajectory
from kept_lib.vlm.tokenizer import IMAGE_PAD

#: Time offsets of the 7 front frames / history poses, oldest first.
FRAME_OFFSETS_S: tuple[float, ...] = (-3.0, -2.5, -2.0, -1.5, -1.0, -0.5, 0.0)
#: Camera order of ``surround_paths`` (docs/contracts.md).
SURROUND_CAMERAS: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
#: PIL ``Image.info`` key under which loaded images carry a stable cache key (path @ size).
IMAGE_KEY = "kept_key"


@dataclass
class SceneInputs:
    """Everything the prompt says about one clip (units: m, m/s, m/s^2, rad/s; t0 ego frame).

    Attributes:
        front_images: 7 CAM_FRONT frames t0-3.0 ... t0, oldest first, already resized; None = text only.
        surround_images: 6 cameras at t0 in SURROUND_CAMERAS order, or None.
        hist_x, hist_y, hist_speed_mps: (7,) past poses t0-3.0 ... t0 (last is 0, 0, current speed).
        speed_mps, accel_forward, accel_left, yaw_rate: ego status at t0.
        nav_command: high-level command string; nav_x, nav_y: waypoint in the t0 frame or None.
        future: (x, y, speed_mps), each (6,), at +0.5 ... +3.0 s, or None (unknown / not to be shown).
        clip_id: the clip's id (for bookkeeping; not shown to the model).
    """

    front_images: list[Image.Image] | None
    surround_images: list[Image.Image] | None
    hist_x: np.ndarray
    hist_y: np.ndarray
    hist_speed_mps: np.ndarray
    speed_mps: float
    accel_forward: float
    accel_left: float
    yaw_rate: float
    nav_command: str
    nav_x: float | None = None
    nav_y: float | None = None
    future: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    clip_id: str = ""


# ----------------------------------------------------------------------------------------------- images


class ImageCache(LRUCache[str, Image.Image]):
    """Loaded, resized, RGB images by (path, size), least-recently-used eviction.

    Exemplars come from the kb and recur across queries, so the predict stage keeps their frames here
    instead of decoding the same file again for every query.
    """

    def __init__(self, max_items: int = 4096) -> None:
        super().__init__(max_items)

    def get(self, path: Path, size: tuple[int, int]) -> Image.Image:
        return self.get_or_compute(f"{path}@{size[0]}x{size[1]}", lambda: load_image(path, size))


def load_image(path: Path, size: tuple[int, int]) -> Image.Image:
    """Open an image as RGB and resize it to ``size`` = (width, height) (bilinear).

    The result carries ``info[IMAGE_KEY] = "<path>@<w>x<h>"``, the key of the processed-pixel cache.

    Raises:
        StageInputError: the file is missing or unreadable.
    """
    path = Path(path)
    try:
        with Image.open(path) as im:
            img = im.convert("RGB")
    except FileNotFoundError:
        raise StageInputError(f"image file {path} does not exist") from None
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        # UnidentifiedImageError / "image file is truncated" are OSErrors; some PIL plugins raise the others.
        raise StageInputError(f"image file {path} is not a readable image (corrupt or truncated?): {e}") from None
    if img.size != tuple(size):
        img = img.resize(tuple(size), Image.BILINEAR)
    img.info[IMAGE_KEY] = f"{path}@{size[0]}x{size[1]}"
    return img


def _floats(row: Mapping[str, Any], name: str, n: int) -> np.ndarray:
    if name not in row:
        raise StageInputError(f"clip row has no field {name!r}")
    try:
        a = np.asarray(row[name], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise StageInputError(f"clip row field {name!r} is not a list of numbers") from None
    if a.shape != (n,):
        raise StageInputError(f"clip row field {name!r} must have {n} values, got {a.shape[0]}")
    return a


def _scalar(row: Mapping[str, Any], name: str, nullable: bool = False) -> float | None:
    if name not in row:
        raise StageInputError(f"clip row has no field {name!r}")
    v = row[name]
    if v is None or (isinstance(v, float) and math.isnan(v)):
        if nullable:
            return None
        raise StageInputError(f"clip row field {name!r} is null")
    try:
        return float(v)
    except (TypeError, ValueError):
        raise StageInputError(f"clip row field {name!r} is not a number: {v!r}") from None


def _command(v: Any) -> str:
    """nav_command, with null (pandas None / NaN) meaning "none"."""
    if v is None or (isinstance(v, float) and math.isnan(v)) or not str(v).strip():
        return "none"
    return str(v)


def scene_from_clip_row(
    row: Mapping[str, Any],
    dataroot: Path,
    image_size: tuple[int, int],
    load_surround: bool = False,
    *,
    load_front: bool = True,
    with_future: bool = True,
    image_cache: ImageCache | None = None,
) -> SceneInputs:
    """Build the prompt inputs of one clip from a clips-table row (docs/contracts.md schema).

    Args:
        row: one row of a clips parquet (a dict or a pandas Series).
        dataroot: the nuScenes dataroot the row's image paths are relative to.
        image_size: (width, height) every image is resized to (``VLMConfig.image_size``).
        load_surround: also load the 6 surround cameras at t0 (Stage B).
        load_front: load the 7 front frames (False: front_images None).
        with_future: fill ``future`` from fut_x / fut_y / fut_speed (False, or absent columns: None).
        image_cache: reuse decoded images across calls.

    Raises:
        StageInputError: a field is missing or malformed, or an image file is missing (message names it).
    """
    dataroot = Path(dataroot)

    def _load(rel: str) -> Image.Image:
        p = dataroot / str(rel)
        return image_cache.get(p, image_size) if image_cache is not None else load_image(p, image_size)

    def _images(field: str, expected: int) -> list[Image.Image]:
        if field not in row:
            raise StageInputError(f"clip row has no field '{field}'")
        paths = list(row[field])
        if len(paths) != expected:
            raise StageInputError(f"clip row field '{field}' must have {expected} paths, got {len(paths)}")
        return [_load(p) for p in paths]

    front = _images("front_paths", len(FRAME_OFFSETS_S)) if load_front else None
    surround = _images("surround_paths", len(SURROUND_CAMERAS)) if load_surround else None
    future = None
    if with_future and "fut_x" in row:
        future = (_floats(row, "fut_x", 6), _floats(row, "fut_y", 6), _floats(row, "fut_speed", 6))
    nav_x = _scalar(row, "nav_x", nullable=True) if "nav_x" in row else None
    nav_y = _scalar(row, "nav_y", nullable=True) if "nav_y" in row else None
    if (nav_x is None) != (nav_y is None):
        nav_x = nav_y = None
    return SceneInputs(
        front_images=front,
        surround_images=surround,
        hist_x=_floats(row, "hist_x", 7),
        hist_y=_floats(row, "hist_y", 7),
        hist_speed_mps=_floats(row, "hist_speed", 7),
        speed_mps=_scalar(row, "speed_mps"),
        accel_forward=_scalar(row, "accel_forward"),
        accel_left=_scalar(row, "accel_left"),
        yaw_rate=_scalar(row, "yaw_rate"),
        nav_command=_command(row.get("nav_command")),
        nav_x=nav_x,
        nav_y=nav_y,
        future=future,
        clip_id=str(row.get("clip_id", "")),
    )


# ----------------------------------------------------------------------------------------------- text

_CONTRACT_TEXT = (
    "Answer with one JSON object and nothing else. Its keys are \"0.5 seconds\", \"1.0 seconds\", "
    "\"1.5 seconds\", \"2.0 seconds\", \"2.5 seconds\" and \"3.0 seconds\"; each value is "
    "{\"x\": ..., \"y\": ..., \"velocity\": ...}, where x (forward) and y (left) are metres from the car's "
    "current position and velocity is in km/h, every number with one decimal."
)

_CONSIDERATIONS = (
    "Avoid collisions with every vehicle, pedestrian and obstacle in view.",
    "Keep speed and heading changing smoothly, as a careful driver would.",
    "Stay on the drivable road, off crosswalk islands, kerbs and barriers.",
    "Treat the navigation waypoint as a direction to head in, not a point to reach within 3 seconds.",
    "Write every number with exactly one decimal.",
)
_NAVIGATION_CONSIDERATION = 3  # index of the one about navigation, left out when the prompt has none


def _considerations(include_command: bool) -> str:
    items = [c for i, c in enumerate(_CONSIDERATIONS) if include_command or i != _NAVIGATION_CONSIDERATION]
    return "When planning:\n" + "\n".join(f"{i}. {c}" for i, c in enumerate(items, start=1))


def system_prompt(task: Literal["front", "surround"], n_exemplars: int, include_ego_status: bool,
                  include_command: bool = True) -> str:
    """The system message text; it names the ego status and the navigation hint only when the scenes show them."""
    if task == "front":
        seen = (
            "7 consecutive front-camera frames taken 3.0, 2.5, 2.0, 1.5, 1.0, 0.5 and 0.0 seconds ago "
            "(oldest first)"
        )
    else:
        seen = "6 camera views around the car at the current moment (front, front-right, front-left, back, back-left, back-right)"
    ego = (
        " You also get the car's current status: speed, forward and leftward acceleration, and yaw rate."
        if include_ego_status
        else ""
    )
    rag = ""
    if n_exemplars > 0:
        rag = (
            f"\nFirst come {n_exemplars} reference scene(s) retrieved because they resemble the target scene, "
            "each answered with the future the car really drove. Compare each of them with the target scene, note what "
            "they share and where they differ, and use that to plan the target scene, which comes last."
        )
    nav = (
        "; and a navigation hint: a high-level command and, when known, a waypoint that only gives "
        "the intended direction" if include_command else ""
    )
    return (
        "You are the motion planner of an autonomous car. Predict where the car will be over the next "
        f"3 seconds. For each scene you receive {seen}; the car's past positions and speeds in its current "
        "frame, where the car is at (0.0, 0.0), x points forward and y to the left, in metres, with speeds "
        f"in km/h{nav}.{ego}{rag}\n{_considerations(include_command)}\n{_CONTRACT_TEXT}"
    )


def _f1(v: float) -> str:
    s = f"{float(v):.1f}"
    return "0.0" if s == "-0.0" else s


def _state_text(s: SceneInputs, include_ego_status: bool, include_command: bool = True) -> str:
    """A scene's state lines. Past states (t0-3.0 ... t0-0.5 s) are always there; every t0 kinematic
    quantity (current speed, accelerations, yaw rate) only with ``include_ego_status``; the navigation
    line (GT-derived command, optional waypoint) only with ``include_command``."""
    past = "; ".join(
        f"{-t:.1f} s ago ({_f1(x)}, {_f1(y)}, {_f1(v * KMH_PER_MPS)})"
        for t, x, y, v in zip(FRAME_OFFSETS_S[:-1], s.hist_x[:-1], s.hist_y[:-1], s.hist_speed_mps[:-1])
    )
    lines = [f"Past states (x m, y m, speed km/h): {past}."]
    if include_ego_status:
        lines.append(f"Current speed: {_f1(s.speed_mps * KMH_PER_MPS)} km/h.")
    if include_command:
        nav = f"Navigation: {s.nav_command.replace('_', ' ')}"
        if s.nav_x is not None and s.nav_y is not None:
            nav += f", waypoint ({_f1(s.nav_x)}, {_f1(s.nav_y)})"
        lines.append(nav + ".")
    if include_ego_status:
        lines.append(
            f"Ego status: speed {_f1(s.speed_mps * KMH_PER_MPS)} km/h, forward acceleration "
            f"{s.accel_forward:.2f} m/s^2, leftward acceleration {s.accel_left:.2f} m/s^2, "
            f"yaw rate {s.yaw_rate:.3f} rad/s."
        )
    return "\n".join(lines)


def _scene_content(s: SceneInputs, task: str, header: str) -> list[dict[str, Any]]:
    content: list[dict[str, Any]] = [{"type": "text", "text": header}]
    if task == "front":
        images = s.front_images
        labels = [f"\nFrame at {t:.1f} s: " for t in FRAME_OFFSETS_S]
        if images is not None and len(images) != len(labels):
            raise ValueError(f"scene {s.clip_id!r}: front_images must hold 7 frames, got {len(images)}")
    else:
        images = s.surround_images
        labels = [f"\n{cam}: " for cam in SURROUND_CAMERAS]
        if images is None:
            raise ValueError(f"scene {s.clip_id!r}: task 'surround' needs surround_images")
        if len(images) != len(labels):
            raise ValueError(f"scene {s.clip_id!r}: surround_images must hold 6 views, got {len(images)}")
    for i, label in enumerate(labels):
        content.append({"type": "text", "text": label})
        if images is not None:
            content.append({"type": "image", "image": images[i]})
    return content


#: The request closing every scene's user turn (the exemplars' and the target's alike).
_REQUEST = "Predict the car's trajectory over the next 3 seconds."


def build_messages(
    target: SceneInputs,
    exemplars: Sequence[SceneInputs],
    include_ego_status: bool,
    task: Literal["front", "surround"] = "front",
    *,
    with_answer: bool = False,
    include_command: bool = True,
) -> list[dict[str, Any]]:
    """The chat of one sample: system, a user/assistant pair per exemplar, the target, (the answer).

    Args:
        target: the scene to plan.
        exemplars: retrieved reference scenes, most similar first; each must have ``future``.
        include_ego_status: show the t0 ego status (current speed, accelerations, yaw rate) in every scene;
            without it only the past states t0-3.0 ... t0-0.5 s remain (``VLMConfig.include_ego_status``).
        task: "front" (7 front frames; Stage C and inference) or "surround" (6 cameras; Stage B).
        with_answer: append the assistant turn holding ``target.future`` in the contract format (training).
        include_command: show the navigation line (``VLMConfig.include_command``); the command is derived
            from the GT endpoint, so False is the protocol where nothing in the prompt reads after t0.

    Returns:
        Hugging Face chat messages; content items are {"type": "text", "text"} or {"type": "image", "image"}.

    Raises:
        ValueError: an exemplar without a future, wrong image counts, or with_answer without a future.
    """
    if task not in ("front", "surround"):
        raise ValueError(f"task must be 'front' or 'surround', got {task!r}")
    k = len(exemplars)
    messages: list[dict[str, Any]] = [
        {"role": "system", "content": [{"type": "text", "text": system_prompt(task, k, include_ego_status, include_command)}]}
    ]
    for i, ex in enumerate(exemplars, start=1):
        if ex.future is None:
            raise ValueError(f"exemplar {i} ({ex.clip_id!r}) has no ground-truth future to show")
        content = _scene_content(ex, task, f"Reference scene {i} of {k}.")
        content.append(
            {
                "type": "text",
                "text": "\n" + _state_text(ex, include_ego_status, include_command) + "\n" + _REQUEST,
            }
        )
        # the exemplar's real future is its answer turn: few-shot pairs keep user/assistant alternation
        messages.append({"role": "user", "content": content})
        messages.append({"role": "assistant", "content": [{"type": "text", "text": format_trajectory(*ex.future)}]})
    content = _scene_content(target, task, "Target scene." if k else "Scene.")
    content.append(
        {
            "type": "text",
            "text": "\n" + _state_text(target, include_ego_status, include_command) + "\n" + _REQUEST,
        }
    )
    messages.append({"role": "user", "content": content})
    if with_answer:
        if target.future is None:
            raise ValueError(f"with_answer=True but target {target.clip_id!r} has no future")
        messages.append({"role": "assistant", "content": [{"type": "text", "text": format_trajectory(*target.future)}]})
    return messages


def collect_images(messages: Sequence[Mapping[str, Any]]) -> list[Image.Image]:
    """Every image of the chat, in the order the chat template emits their placeholders."""
    out = []
    for m in messages:
        content = m.get("content")
        if isinstance(content, str):
            continue
        for item in content or []:
            if item.get("type") == "image":
                img = item.get("image")
                if img is None:
                    raise ValueError("an image item has no 'image' (a PIL image is required)")
                out.append(img)
    return out


def messages_text(messages: Sequence[Mapping[str, Any]]) -> str:
    """The concatenated text items of a chat (for tokenizer corpora and debugging)."""
    parts = []
    for m in messages:
        content = m.get("content")
        if isinstance(content, str):
            parts.append(content)
            continue
        parts.extend(item["text"] for item in content or [] if item.get("type") == "text")
    return "\n".join(parts)


# ----------------------------------------------------------------------------------------------- encoding


def encode_messages(processor, messages: Sequence[Mapping[str, Any]], images: Sequence[Image.Image] | None, add_generation_prompt: bool):
    """Tokenise one chat with its images through the processor.

    Args:
        processor: a Qwen2-VL / Qwen2.5-VL processor (``load_vlm``).
        messages: from ``build_messages``.
        images: ``collect_images(messages)`` (None: collected here).
        add_generation_prompt: end with ``<|im_start|>assistant\\n`` (inference); False for a training
            chat that already holds its assistant turn.

    Returns:
        BatchFeature with input_ids (1, T), attention_mask (1, T), mm_token_type_ids (1, T),
        pixel_values (N_patches, C*2*14*14) and image_grid_thw (N_images, 3) when there are images.
    """
    return encode_batch(processor, [messages], add_generation_prompt, images=[images] if images is not None else None)


class PixelCache(LRUCache[str, tuple[Any, Any]]):
    """Processed ``pixel_values`` and ``image_grid_thw`` per image key (``Image.info[IMAGE_KEY]``).

    The Qwen2-VL image processor treats each image independently, so an exemplar frame seen by many
    queries is normalised and patchified once. Images without a key (not loaded through
    ``load_image``) are processed every time.
    """

    def __init__(self, max_items: int = 8192) -> None:
        super().__init__(max_items)

    def lookup(self, processor, images: Sequence[Image.Image]) -> list[tuple[Any, Any]]:
        """(pixel_values (n_i, D), grid_thw (3,)) for each image, processing only the misses in one call."""

        def process(firsts: list[int]) -> list[tuple[Any, Any]]:
            feats = processor.image_processor(images=[images[i] for i in firsts], return_tensors="pt")
            grids = feats["image_grid_thw"]  # (n, 3)
            pv = feats["pixel_values"].split(grids.prod(dim=1).tolist(), dim=0)  # n x (patches_i, C*T*P*P)
            return [(pv[j], grids[j]) for j in range(len(firsts))]

        return self.get_or_compute_many([img.info.get(IMAGE_KEY) for img in images], process)


def encode_batch(
    processor,
    batch_messages: Sequence[Sequence[Mapping[str, Any]]],
    add_generation_prompt: bool,
    *,
    images: Sequence[Sequence[Image.Image]] | None = None,
    pixel_cache: PixelCache | None = None,
):
    """Tokenise several chats into one padded batch (padding side: the tokenizer's).

    Without ``pixel_cache`` this is ``processor(text=..., images=...)``. With it, the pixels come from the
    cache and the image-pad expansion is done here, exactly as the processor does it (tested equal).

    Returns:
        BatchFeature: input_ids (B, T), attention_mask (B, T), mm_token_type_ids (B, T),
        pixel_values (sum N_patches, D), image_grid_thw (N_images, 3).
    """
    import torch
    from transformers import BatchFeature

    texts = [
        processor.apply_chat_template(list(m), tokenize=False, add_generation_prompt=add_generation_prompt)
        for m in batch_messages
    ]
    per_chat = [list(imgs) for imgs in images] if images is not None else [collect_images(m) for m in batch_messages]
    flat = [img for imgs in per_chat for img in imgs]
    for t, imgs in zip(texts, per_chat):
        if t.count(IMAGE_PAD) != len(imgs):
            raise ValueError(f"chat has {t.count(IMAGE_PAD)} image placeholders but {len(imgs)} images")
    if pixel_cache is None:
        return processor(text=texts, images=flat or None, return_tensors="pt", padding=True)
    items = pixel_cache.lookup(processor, flat)
    merge = processor.image_processor.merge_size
    expanded, k = [], 0
    for t in texts:
        parts = t.split(IMAGE_PAD)
        out = [parts[0]]
        for p in parts[1:]:
            n = int(items[k][1].prod().item()) // (merge * merge)
            out.append(IMAGE_PAD * n)
            out.append(p)
            k += 1
        expanded.append("".join(out))
    tok = processor.tokenizer(expanded, return_tensors="pt", padding=True)
    image_id = processor.image_token_id
    data = {
        "input_ids": tok["input_ids"],
        "attention_mask": tok["attention_mask"],
        "mm_token_type_ids": (tok["input_ids"] == image_id).to(torch.int64),
    }
    if items:
        data["pixel_values"] = torch.cat([pv for pv, _ in items], dim=0)
        data["image_grid_thw"] = torch.stack([g for _, g in items], dim=0)
    return BatchFeature(data=data)


# ----------------------------------------------------------------------------------------------- corpus


def prompt_corpus(seed: int = 0, n_scenes: int = 64) -> list[str]:
    """Texts a tiny tokenizer is trained on: system prompts, rendered scenes and contract answers.

    Deterministic by seed. The numbers are drawn so that every digit, sign and separator appears.
    """
    rng = np.random.RandomState(seed)
    commands = ["go straight", "turn left", "turn right", "keep lane", "change lane left", "change lane right", "stop", "none"]
    texts = []
    for task in ("front", "surround"):
        for k in range(0, 6):
            for ego in (False, True):
                for command in (False, True):
                    texts.append(system_prompt(task, k, ego, command))
    for i in range(n_scenes):
        speed = float(rng.uniform(0, 20))
        hist_x = np.cumsum(rng.uniform(0, 6, 7)) - 0.0
        hist_x = hist_x - hist_x[-1]
        fut_x = np.cumsum(rng.uniform(0, 6, 6))
        s = SceneInputs(
            front_images=None,
            surround_images=None,
            hist_x=hist_x,
            hist_y=rng.normal(0, 2, 7),
            hist_speed_mps=rng.uniform(0, 20, 7),
            speed_mps=speed,
            accel_forward=float(rng.normal(0, 1)),
            accel_left=float(rng.normal(0, 1)),
            yaw_rate=float(rng.normal(0, 0.1)),
            nav_command=commands[i % len(commands)],
            nav_x=float(rng.uniform(-5, 60)) if i % 3 else None,
            nav_y=float(rng.normal(0, 10)) if i % 3 else None,
            future=(fut_x, rng.normal(0, 3, 6), rng.uniform(0, 25, 6)),
        )
        msgs = build_messages(s, [s] * (i % 3), include_ego_status=bool(i % 2), with_answer=True,
                              include_command=(i // 2) % 2 == 0)
        texts.append(messages_text(msgs[1:]))
    return texts

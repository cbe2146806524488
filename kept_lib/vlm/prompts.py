"""Prompt text: one chat builder for training and inference (paper §3.5; structure from reference notes §3).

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

The scenes come from ``kept_lib.vlm.scene_inputs`` (``scene_from_clip_row``); a chat becomes model
inputs in ``kept_lib.vlm.chat_encoding`` (``encode_batch``). ``prompt_corpus`` renders the texts the
tiny tokenizer is trained on.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from kept_lib.dataset.constants import HISTORY_TIMES_S, SURROUND_CAMERAS
from kept_lib.vlm.contract import KMH_PER_MPS, format_trajectory
from kept_lib.vlm.scene_inputs import SceneInputs

if TYPE_CHECKING:
    from PIL import Image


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
        for t, x, y, v in zip(HISTORY_TIMES_S[:-1], s.hist_x[:-1], s.hist_y[:-1], s.hist_speed_mps[:-1])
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
        labels = [f"\nFrame at {t:.1f} s: " for t in HISTORY_TIMES_S]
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

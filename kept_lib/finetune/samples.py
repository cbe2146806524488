"""The SFT sample sets of the three stages, built from the clip tables.

A *sample* is a plain JSON-serialisable dict::

    {"id": str, "task": str, "clip_id": str, "exemplar_ids": [str], "messages": [...], "answer": str}

``messages`` is the prompt (system + user turns, no assistant turn) in Hugging Face chat format, with each
image item holding the image's path relative to the dataroot (``{"type": "image", "image": "samples/..."}``)
instead of pixels; ``answer`` is the assistant text the loss is computed on. Storing and exporting samples
is ``kept_lib.finetune.sft_files``; turning them into model tensors is ``kept_lib.finetune.encoding``.

- Stage A (spatial VQA, paper §3.4.1): from ``vqa_objects.parquet``, per visible object up to three
  questions -- classify it (marked by its 2-D box, or described by its distance and side), its size
  (w / l / h) and its distance -- each from several templates, drawn by seed, on the clip's CAM_FRONT t0 image.
- Stage B (§3.4.2): the 6 surround cameras at t0, past 3 s, speed, waypoint (+ ego status) -> the future.
- Stage C (§3.4.3): the 7 front frames, past states, navigation (+ ego status) -> the future, preceded by the
  clip's top-K retrieved exemplars (from the finetune subset's retrieval, which excludes its own scene), as
  at inference.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from kept_lib.dataset.paths import RootedPaths
from kept_lib.engine.stage_api import StageInputError

# ------------------------------------------------------------------------------------------ Stage A: VQA

STAGE_A_SYSTEM = (
    "You are the perception module of an autonomous car. You see the image of its front camera. "
    "Boxes are given as [x0, y0, x1, y1] in image coordinates scaled to 0-1000 (x right, y down). "
    "Sizes and distances are in metres; the distance is measured from the car on the ground plane. "
    "Answer with one JSON object and nothing else, every number with one decimal."
)

#: Questions per task; ``{box}``, ``{category}``, ``{distance}`` and ``{side}`` are filled per object.
STAGE_A_TEMPLATES: dict[str, tuple[str, ...]] = {
    "classify": (
        "What kind of object is inside the box {box}?",
        "Name the category of the object marked by the box {box}.",
        "Which object class does the region {box} show?",
        "There is an object about {distance} m away on the {side} of the image. What is it?",
        "What is the object roughly {distance} m from the car, {side} in view?",
    ),
    "size": (
        "How big is the object in the box {box}? Give its width, length and height.",
        "Estimate the width, length and height of the {category} at {box}.",
        "What are the dimensions of the {category} marked by {box}?",
    ),
    "distance": (
        "How far is the {category} in the box {box} from the car?",
        "What is the distance from the car to the object at {box}?",
        "Estimate how many metres away the {category} at {box} is.",
    ),
}


def category_name(category: str) -> str:
    """A short readable class name for a nuScenes category ("vehicle.car" -> "car",
    "human.pedestrian.adult" -> "pedestrian", "movable_object.trafficcone" -> "traffic cone")."""
    special = {
        "human.pedestrian": "pedestrian",
        "movable_object.trafficcone": "traffic cone",
        "movable_object.barrier": "barrier",
        "movable_object.pushable_pullable": "pushable object",
        "movable_object.debris": "debris",
        "static_object.bicycle_rack": "bicycle rack",
        "vehicle.emergency": "emergency vehicle",
        "vehicle.construction": "construction vehicle",
    }
    c = str(category)
    for prefix, name in special.items():
        if c.startswith(prefix):
            return name
    parts = c.split(".")
    leaf = parts[1] if len(parts) > 1 else parts[0]
    return leaf.replace("_", " ")


def _f1(v: float) -> str:
    s = f"{float(v):.1f}"
    return "0.0" if s == "-0.0" else s


def _box_1000(row: Mapping[str, Any], width: int, height: int) -> list[int]:
    x0, y0, x1, y1 = (float(row[k]) for k in ("box2d_x0", "box2d_y0", "box2d_x1", "box2d_y1"))
    sx, sy = 1000.0 / width, 1000.0 / height
    return [int(round(min(max(v, 0.0), 1000.0))) for v in (x0 * sx, y0 * sy, x1 * sx, y1 * sy)]


def stage_a_answer(task: str, row: Mapping[str, Any]) -> str:
    """The target JSON of one VQA task for one object row."""
    if task == "classify":
        return json.dumps({"category": category_name(row["category"])})
    if task == "size":
        return "{" + ", ".join(f'"{k}": {_f1(row[k])}' for k in ("width", "length", "height")) + "}"
    if task == "distance":
        return '{"distance": ' + _f1(row["distance"]) + "}"
    raise ValueError(f"unknown Stage A task {task!r}")


def _image_size_of(path: Path, cache: dict[Path, tuple[int, int]]) -> tuple[int, int]:
    if path not in cache:
        from PIL import Image

        try:
            with Image.open(path) as im:  # reads the header only
                cache[path] = im.size
        except (FileNotFoundError, OSError) as e:
            raise StageInputError(f"image file {path} is missing or unreadable: {e}") from None
    return cache[path]


def build_stage_a_samples(
    vqa: pd.DataFrame,
    clips: pd.DataFrame,
    dataroot: Path,
    *,
    tasks: Sequence[str] = ("classify", "size", "distance"),
    questions_per_object: int = 3,
    min_visibility: int = 2,
    max_distance_m: float = 80.0,
    max_samples: int = 0,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """Spatial VQA samples on the CAM_FRONT t0 image of each clip.

    Args:
        vqa: ``vqa_objects.parquet`` rows (clip_id, category, width, length, height, distance,
            box2d_x0..y1 in CAM_FRONT pixels, visibility).
        clips: the clips whose objects to use (their ``front_paths[-1]`` is the t0 image).
        dataroot: the dataset root the image paths are relative to (for the image's pixel size).
        tasks: which of "classify", "size", "distance".
        questions_per_object: questions per object (each a different task; capped at ``len(tasks)``).
        min_visibility: keep objects with ``visibility >= min_visibility`` (nuScenes levels 1..4).
        max_distance_m: drop objects farther than this.
        max_samples: cap on the number of samples (0 = none); a seeded subset keeps task proportions.
        seed: seeds task choice, templates and the subset.

    Returns:
        Samples (see the module docstring), in a seeded order.

    Raises:
        StageInputError: a needed column is missing.
    """
    need = ["clip_id", "category", "width", "length", "height", "distance",
            "box2d_x0", "box2d_y0", "box2d_x1", "box2d_y1"]
    missing = [c for c in need if c not in vqa.columns]
    if missing:
        raise StageInputError(f"vqa_objects.parquet lacks columns {missing}")
    for c in ("clip_id", "front_paths"):
        if c not in clips.columns:
            raise StageInputError(f"clips table lacks column {c!r}")
    unknown = sorted(set(tasks) - set(STAGE_A_TEMPLATES))
    if unknown:
        raise ValueError(f"unknown Stage A tasks {unknown}")
    rng = np.random.RandomState(seed)
    t0_image = {str(cid): str(list(fp)[-1]) for cid, fp in zip(clips["clip_id"], clips["front_paths"])}
    rows = vqa[vqa["clip_id"].astype(str).isin(t0_image)]
    if "visibility" in rows.columns:
        vis = pd.to_numeric(rows["visibility"], errors="coerce").fillna(4)
        rows = rows[vis >= min_visibility]
    rows = rows[pd.to_numeric(rows["distance"], errors="coerce") <= max_distance_m]
    rows = rows.sort_values(["clip_id", "distance"], kind="stable").reset_index(drop=True)
    sizes: dict[Path, tuple[int, int]] = {}
    rooted = RootedPaths(dataroot)
    samples: list[dict[str, Any]] = []
    n_q = min(questions_per_object, len(tasks))
    for i, row in enumerate(rows.to_dict("records")):
        image = t0_image[str(row["clip_id"])]
        w, h = _image_size_of(rooted.join(image, f"clip {row['clip_id']!r}, field front_paths"), sizes)
        box = _box_1000(row, w, h)
        cx = (box[0] + box[2]) / 2
        fields = {
            "box": "[" + ", ".join(str(v) for v in box) + "]",
            "category": category_name(row["category"]),
            "distance": str(int(round(float(row["distance"])))),
            "side": "left" if cx < 333 else ("right" if cx > 667 else "centre"),
        }
        for task in rng.permutation(list(tasks))[:n_q]:
            templates = STAGE_A_TEMPLATES[str(task)]
            question = templates[rng.randint(len(templates))].format(**fields)
            samples.append({
                "id": f"a/{row['clip_id']}/{row.get('instance_token', i)}/{task}",
                "task": str(task),
                "clip_id": str(row["clip_id"]),
                "exemplar_ids": [],
                "messages": [
                    {"role": "system", "content": [{"type": "text", "text": STAGE_A_SYSTEM}]},
                    {"role": "user", "content": [{"type": "image", "image": image},
                                                 {"type": "text", "text": question}]},
                ],
                "answer": stage_a_answer(str(task), row),
            })
    order = rng.permutation(len(samples))
    if max_samples and len(samples) > max_samples:
        order = order[:max_samples]
    return [samples[i] for i in order]


# --------------------------------------------------------------------------------- Stage B / C: planning


def _path_scene(row: Mapping[str, Any], load_surround: bool, load_front: bool):
    """SceneInputs of a clip row whose image slots hold relative path strings (no pixels loaded)."""
    from kept_lib.vlm.scene_inputs import scene_from_clip_row

    scene = scene_from_clip_row(row, Path("."), (0, 0), load_surround=False, load_front=False)
    if load_front:
        scene.front_images = [str(p) for p in row["front_paths"]]  # type: ignore[assignment]
        if len(scene.front_images) != 7:
            raise StageInputError(f"clip {row.get('clip_id')!r}: front_paths must hold 7 paths")
    if load_surround:
        scene.surround_images = [str(p) for p in row["surround_paths"]]  # type: ignore[assignment]
        if len(scene.surround_images) != 6:
            raise StageInputError(f"clip {row.get('clip_id')!r}: surround_paths must hold 6 paths")
    return scene


def _valid_future(clips: pd.DataFrame) -> pd.DataFrame:
    if "fut_valid" not in clips.columns:
        return clips
    ok = clips["fut_valid"].map(lambda v: bool(np.all(np.asarray(v, dtype=bool))))
    return clips[ok.to_numpy()]


def split_messages(messages: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], str]:
    if not messages or messages[-1]["role"] != "assistant":
        raise ValueError("a training chat must end with the assistant turn")
    answer = "".join(item["text"] for item in messages[-1]["content"] if item.get("type") == "text")
    return messages[:-1], answer


def build_stage_b_samples(
    clips: pd.DataFrame,
    *,
    include_ego_status: bool,
    include_command: bool = True,
    max_samples: int = 0,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """Surround-view trajectory samples (6 cameras at t0, no exemplars), one per clip with a full future.

    ``include_ego_status`` / ``include_command``: the input protocol's switches (``VLMConfig``), as in
    ``kept_lib.vlm.prompts.build_messages``.

    Raises:
        StageInputError: a clip row lacks a field the prompt needs.
    """
    from kept_lib.vlm.prompts import build_messages

    clips = _valid_future(clips)
    rng = np.random.RandomState(seed)
    order = rng.permutation(len(clips))
    if max_samples and len(order) > max_samples:
        order = order[:max_samples]
    records = clips.to_dict("records")
    out = []
    for i in order:
        row = records[i]
        scene = _path_scene(row, load_surround=True, load_front=False)
        msgs, answer = split_messages(
            build_messages(scene, [], include_ego_status, task="surround", with_answer=True,
                           include_command=include_command)
        )
        out.append({"id": f"b/{row['clip_id']}", "task": "surround_trajectory", "clip_id": str(row["clip_id"]),
                    "exemplar_ids": [], "messages": msgs, "answer": answer})
    return out


def build_stage_c_samples(
    clips: pd.DataFrame,
    retrieval: pd.DataFrame | None,
    exemplar_clips: pd.DataFrame | None,
    *,
    top_k: int,
    include_ego_status: bool,
    include_command: bool = True,
    max_samples: int = 0,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """Front-view 7-frame trajectory samples, each with its top-K retrieved exemplars first.

    Args:
        clips: the training (or validation) clips.
        retrieval: ``retrieve/<subset>.parquet`` (clip_id, neighbor_ids best first); needed when top_k > 0.
        exemplar_clips: the kb clips the neighbour ids point to (their frames and futures); needed when top_k > 0.
        top_k: exemplars per prompt (0 = none).
        include_ego_status: the t0 ego status (current speed, accelerations, yaw rate) in every scene.
        include_command: the navigation line (GT-derived command) in every scene.
        max_samples: cap (0 = none), a seeded subset.
        seed: seeds the subset.

    Exemplars are chosen by ``kept_lib.vlm.exemplars.choose_exemplars``, the rule predict uses: the first
    top_k neighbours with a finite future, a neighbour from the clip's own scene being an error.

    Raises:
        StageInputError: a clip has no retrieval row, fewer than top_k usable neighbours, a neighbour id
            that is not in ``exemplar_clips``, or one from its own scene.
    """
    from kept_lib.vlm.exemplars import choose_exemplars
    from kept_lib.vlm.prompts import build_messages

    clips = _valid_future(clips)
    rng = np.random.RandomState(seed)
    order = rng.permutation(len(clips))
    if max_samples and len(order) > max_samples:
        order = order[:max_samples]
    records = clips.to_dict("records")
    chosen = [records[i] for i in order]
    # the one exemplar rule predict uses at inference (skip non-finite futures, own scene = leak error)
    choice = choose_exemplars(chosen, retrieval, exemplar_clips, top_k, "the retrieval table")
    out = []
    for row, ex_rows in zip(chosen, choice.rows):
        cid = str(row["clip_id"])
        ex_ids = [str(r["clip_id"]) for r in ex_rows]
        target = _path_scene(row, load_surround=False, load_front=True)
        exemplars = [_path_scene(r, load_surround=False, load_front=True) for r in ex_rows]
        msgs, answer = split_messages(
            build_messages(target, exemplars, include_ego_status, task="front", with_answer=True,
                           include_command=include_command)
        )
        out.append({"id": f"c/{cid}", "task": "front_trajectory", "clip_id": cid, "exemplar_ids": ex_ids,
                    "messages": msgs, "answer": answer})
    return out


__all__ = [
    "STAGE_A_SYSTEM",
    "STAGE_A_TEMPLATES",
    "build_stage_a_samples",
    "build_stage_b_samples",
    "build_stage_c_samples",
    "category_name",
    "stage_a_answer",
]

"""Scene-level split of the official train scenes (the work of the ``split`` stage), with a leak check.

Subsets ``encoder``, ``finetune``, ``kb`` and ``val`` are drawn from the official *train* scenes;
``test`` is the official *val* split. Whole scenes are assigned, never single samples: the paper
drew samples, which lets near-duplicate clips of one scene sit in both the knowledge base and the
evaluation set; assigning scenes makes that impossible, and :func:`check_split_leaks` proves it for
every artifact.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from kept_lib.clips.config import ALL_SUBSETS, TRAIN_SUBSETS, SplitConfig
from kept_lib.engine.stage_api import StageInputError


class SplitLeakError(StageInputError):
    """A scene (or a clip's frame) belongs to two subsets."""


def check_split_leaks(subsets: dict[str, list[str]]) -> dict:
    """Check that no scene is listed twice, within a subset or across subsets.

    Args:
        subsets: subset name -> scene names.

    Returns:
        ``{"passed": True, "n_scenes": ..., "n_subsets": ...}``.

    Raises:
        SplitLeakError: naming the first scene found in two subsets (or twice in one).
    """
    owner: dict[str, str] = {}
    for name in sorted(subsets):
        for scene in subsets[name]:
            if scene in owner:
                where = f"twice in {name!r}" if owner[scene] == name else f"in both {owner[scene]!r} and {name!r}"
                raise SplitLeakError(f"split leak: scene {scene!r} is {where}")
            owner[scene] = name
    return {"passed": True, "n_scenes": len(owner), "n_subsets": len(subsets)}


def split_scenes(
    train_scenes: dict[str, int],
    proportions: dict[str, float],
    seed: int,
) -> dict[str, list[str]]:
    """Assign whole train scenes to the train subsets so that sample counts follow ``proportions``.

    Deterministic: scenes are sorted by name, shuffled with ``numpy.random.default_rng(seed)``; the
    first scenes go one to each subset with a positive weight (so none is empty when there are at
    least as many scenes as such subsets), then each following scene goes to the subset furthest
    below its sample target (largest ``(target - have) / target``), ties to the first in
    ``TRAIN_SUBSETS`` order.

    Args:
        train_scenes: scene name -> number of samples (keyframes) in it.
        proportions: subset -> relative weight (``SplitConfig.proportions``).
        seed: shuffle seed.

    Returns:
        subset -> sorted scene names, for every subset in ``TRAIN_SUBSETS``.
    """
    names = sorted(train_scenes)
    order = [names[i] for i in np.random.default_rng(seed).permutation(len(names))]
    total_w = sum(proportions.values())
    total_samples = sum(train_scenes.values())
    active = [k for k in TRAIN_SUBSETS if proportions[k] > 0]
    target = {k: proportions[k] / total_w * total_samples for k in active}
    have = {k: 0 for k in TRAIN_SUBSETS}
    out: dict[str, list[str]] = {k: [] for k in TRAIN_SUBSETS}
    for i, scene in enumerate(order):
        if i < len(active):
            k = active[i]
        else:
            k = max(active, key=lambda a: ((target[a] - have[a]) / max(target[a], 1e-12), -active.index(a)))
        out[k].append(scene)
        have[k] += train_scenes[scene]
    return {k: sorted(v) for k, v in out.items()}


def make_split(
    scene_samples: dict[str, int],
    official: dict[str, list[str]],
    cfg: SplitConfig,
) -> dict:
    """The split.json content: subsets, seed, proportions, achieved counts, leak check.

    Args:
        scene_samples: scene name -> sample count, for every scene in the dataroot.
        official: ``{"train": [...], "val": [...], ...}`` official scene lists.
        cfg: the split config.

    Raises:
        StageInputError: an official list names a scene that is not in the dataroot, or the
            official train or val list is empty.
        SplitLeakError: the result has a scene in two subsets (never, unless the official lists overlap).
    """
    for key in ("train", cfg.eval_split):
        if key not in official:
            raise StageInputError(f"official splits have no {key!r} list (have {sorted(official)})")
        missing = sorted(set(official[key]) - set(scene_samples))
        if missing:
            raise StageInputError(f"official {key!r} split names scenes not in the dataroot, e.g. {missing[:3]}")
    if not official["train"]:
        raise StageInputError("the official 'train' split is empty: nothing to draw encoder/finetune/kb/val from")
    if not official[cfg.eval_split]:
        raise StageInputError(f"the official {cfg.eval_split!r} split is empty: no test subset")
    subsets = split_scenes({s: scene_samples[s] for s in official["train"]}, cfg.proportions, cfg.seed)
    subsets["test"] = sorted(official[cfg.eval_split])
    leak = check_split_leaks(subsets)
    counts = {k: {"scenes": len(v), "samples": int(sum(scene_samples[s] for s in v))} for k, v in subsets.items()}
    train_total = sum(counts[k]["samples"] for k in TRAIN_SUBSETS) or 1
    total_w = sum(cfg.proportions.values())
    return {
        "subsets": {k: subsets[k] for k in ALL_SUBSETS},
        "seed": cfg.seed,
        "proportions": dict(cfg.proportions),
        "eval_split": cfg.eval_split,
        "counts": counts,
        "achieved_share": {k: counts[k]["samples"] / train_total for k in TRAIN_SUBSETS},
        "target_share": {k: cfg.proportions[k] / total_w for k in TRAIN_SUBSETS},
        "leak_check": leak,
        # Subsets left without a scene (a 0 weight, or fewer train scenes than subsets with a weight):
        # the stages that read them refuse with a message naming the subset (kept_lib.clips.schema).
        "empty_subsets": [k for k in ALL_SUBSETS if not subsets[k]],
    }


def read_split(path: Path) -> dict[str, list[str]]:
    """Read ``split.json`` and re-run the leak check; returns subset -> scene names.

    Raises:
        StageInputError: the file lacks a subset; SplitLeakError: a scene is in two subsets.
    """
    with open(path, encoding="utf-8") as f:
        data = json.load(f)
    subsets = data.get("subsets")
    if not isinstance(subsets, dict):
        raise StageInputError(f"{path}: no 'subsets' mapping")
    missing = [k for k in ALL_SUBSETS if k not in subsets]
    if missing:
        raise StageInputError(f"{path}: subsets {missing} missing")
    check_split_leaks(subsets)
    return {k: list(subsets[k]) for k in ALL_SUBSETS}


def read_scene_samples(dataroot: Path, version: str) -> dict[str, int]:
    """Scene name -> nbr_samples from scene.json: the split needs no other table, so no full devkit load.

    Raises:
        StageInputError: scene.json is missing, not JSON, or a record lacks an integer ``nbr_samples``.
    """
    path = Path(dataroot) / version / "scene.json"
    if not path.exists():
        raise StageInputError(f"nuScenes table {path} does not exist")
    try:
        with open(path, encoding="utf-8") as f:
            scenes = json.load(f)
    except json.JSONDecodeError as e:
        raise StageInputError(f"nuScenes table {path} is not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    try:
        return {r["name"]: int(r["nbr_samples"]) for r in scenes}
    except KeyError as e:
        raise StageInputError(f"{path}: a scene record has no field {e.args[0]!r}") from None
    except (TypeError, ValueError):
        raise StageInputError(f"{path}: must be a list of scene records with an integer 'nbr_samples'") from None

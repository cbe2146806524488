"""The annotation index of the nuScenes tables: sample_annotation joined with instance and category,
checked against the nuScenes taxonomy and sorted by keyframe for range lookups per keyframe.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from kept_lib.clips.geometry import quaternion_to_matrix
from kept_lib.clips.keyframes import Keyframes
from kept_lib.clips.tables import (check_finite, column, float_rows, get_table, lookup_tokens, nonzero_norm, object_array,
                                   token_index)
from kept_lib.dataset.constants import NUSCENES_CATEGORIES
from kept_lib.engine.stage_api import StageInputError

UNKNOWN_CATEGORY = "unknown"


@dataclass
class Annotations:
    """sample_annotation rows sorted by keyframe index, for range lookups per keyframe.

    Attributes:
        keyframe: ``(A,)`` index into :class:`Keyframes` of each annotation's sample, ascending.
        first: ``(N + 1,)`` ``first[k]:first[k+1]`` are the annotations of keyframe k.
        instance_token, category: ``(A,)`` object arrays.
        translation: ``(A, 3)``; size: ``(A, 3)`` (width, length, height); rotation: ``(A, 3, 3)``.
        visibility: ``(A,)`` int8 nuScenes visibility level (0 when unknown).
        unknown_category: annotations whose category was mapped to ``"unknown"`` (policy ``"unknown"``).
    """

    keyframe: np.ndarray
    first: np.ndarray
    instance_token: np.ndarray
    category: np.ndarray
    translation: np.ndarray
    size: np.ndarray
    rotation: np.ndarray
    visibility: np.ndarray
    unknown_category: int = 0


def index_annotations(source: Any, keyframes: Keyframes, needed: np.ndarray | None = None,
                      on_unknown_category: str = "fail") -> Annotations:
    """Join sample_annotation with instance/category and sort it by keyframe.

    Args:
        source: a ``NuScenes`` object or ``{table_name: records}``.
        keyframes: the keyframe index.
        needed: optional ``(N,)`` bool mask of the keyframes whose annotations are wanted; the
            others are dropped before any conversion (eval/VQA rows cover a few subsets only).
        on_unknown_category: ``"fail"`` or ``"unknown"`` (see :func:`_check_categories`).

    Raises:
        StageInputError: an annotation points to an unknown sample, instance or category token, has a
            category name outside the nuScenes taxonomy (policy "fail"), or a non-finite box.
    """
    anns = get_table(source, "sample_annotation")
    n_kf = len(keyframes)
    kf = lookup_tokens(pd.Index(keyframes.sample_token, dtype=object),
                 object_array(column(anns, "sample_token", "sample_annotation")), "sample_token", "sample")
    rows = np.flatnonzero(needed[kf]) if needed is not None else np.arange(len(anns))
    rows = rows[np.argsort(kf[rows], kind="stable")]  # sorted by keyframe for range lookups
    kf_sorted = kf[rows]
    sel = [anns[i] for i in rows]
    inst_tok = object_array(column(sel, "instance_token", "sample_annotation"))
    if sel and "category_name" in sel[0]:
        category = object_array([r["category_name"] for r in sel])  # devkit decoration
    else:
        inst = get_table(source, "instance")
        cat = get_table(source, "category")
        cat_name = object_array(column(cat, "name", "category"))
        inst_cat = lookup_tokens(token_index(column(cat, "token", "category")), object_array(column(inst, "category_token", "instance")),
                           "category_token", "category")
        ip = lookup_tokens(token_index(column(inst, "token", "instance")), inst_tok, "instance_token", "instance")
        category = cat_name[inst_cat[ip]] if len(ip) else object_array([])
    category, n_unknown = _check_categories(category, inst_tok, on_unknown_category)
    # Visibility tokens are "1".."4" in nuScenes; anything else (empty, unknown) counts as level 0.
    vis_level = {"1": 1, "2": 2, "3": 3, "4": 4}
    visibility = np.fromiter((vis_level.get(r["visibility_token"], 0) for r in sel), dtype=np.int8, count=len(sel))
    all_rows = np.arange(len(sel))
    translation = float_rows(sel, all_rows, "translation", 3, "sample_annotation")
    size = float_rows(sel, all_rows, "size", 3, "sample_annotation")
    quat = float_rows(sel, all_rows, "rotation", 4, "sample_annotation")
    ann_tok = object_array([r["token"] for r in sel]) if sel else object_array([])
    check_finite(np.concatenate([translation, size, nonzero_norm(quat)], axis=1), ann_tok, "sample_annotation",
                  lambda i: f"sample {sel[i]['sample_token']!r}", fields="translation/size/rotation")
    return Annotations(
        keyframe=kf_sorted,
        first=np.searchsorted(kf_sorted, np.arange(n_kf + 1), side="left"),
        instance_token=inst_tok,
        category=category,
        translation=translation,
        size=size,
        rotation=quaternion_to_matrix(quat),
        visibility=visibility,
        unknown_category=n_unknown,
    )


def _check_categories(category: np.ndarray, inst_tok: np.ndarray, policy: str) -> tuple[np.ndarray, int]:
    """Apply the unknown-category policy (``ClipsConfig.on_unknown_category``).

    A name outside :data:`kept_lib.dataset.constants.NUSCENES_CATEGORIES` would otherwise drop silently out of the collision
    grid (selected by the ``vehicle`` / ``human`` prefixes) and become a made-up Stage A label.

    Returns:
        (categories, how many annotations were mapped to ``"unknown"``).

    Raises:
        StageInputError: ``policy == "fail"`` and a name is unknown (the message names it and an instance).
    """
    if not len(category):
        return category, 0
    names = pd.unique(category)
    unknown = sorted(str(c) for c in names if c not in NUSCENES_CATEGORIES)
    if not unknown:
        return category, 0
    bad = np.isin(category, np.array(unknown, dtype=object))
    if policy == "fail":
        i = int(np.flatnonzero(bad)[0])
        raise StageInputError(
            f"unknown category {category[i]!r} (instance {inst_tok[i]!r}; {int(bad.sum())} annotations, categories "
            f"{unknown[:5]}) is not in the nuScenes taxonomy; set clips.on_unknown_category='unknown' to map such "
            "annotations to 'unknown' (counted, left out of the collision grid)"
        )
    out = category.copy()
    out[bad] = UNKNOWN_CATEGORY
    return out, int(bad.sum())


def gather_annotations(ann: Annotations, keyframe_idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All annotations of the given keyframes, as (which query, which annotation) index pairs.

    Args:
        ann: the annotation index.
        keyframe_idx: ``(Q,)`` keyframe indices (may repeat).

    Returns:
        ``(query, ann_row)`` int arrays of equal length: annotation ``ann_row[i]`` belongs to keyframe
        ``keyframe_idx[query[i]]``.
    """
    start = ann.first[keyframe_idx]
    count = ann.first[keyframe_idx + 1] - start
    query = np.repeat(np.arange(len(keyframe_idx)), count)
    # position within each query's run: global position minus the run's start offset
    offsets = np.cumsum(count) - count
    within = np.arange(count.sum()) - np.repeat(offsets, count)
    return query, np.repeat(start, count) + within

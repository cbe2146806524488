"""Column views of the nuScenes tables, for joins over whole columns instead of a Python loop per record.

The source is either a loaded ``nuscenes.nuscenes.NuScenes`` (its table attributes) or a plain
mapping ``{table_name: [records]}`` (the JSON files as loaded), so the code runs the same on the
synthetic world, v1.0-mini and v1.0-trainval. Token lookups are ``pandas.Index.get_indexer`` calls
over whole columns; a missing table or field, a dangling token or a non-finite value raises
``StageInputError`` naming it. ``kept_lib.clips.keyframes`` and ``kept_lib.clips.annotation_index`` build
the indexes clip extraction needs from them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from itertools import chain
from typing import Any

import numpy as np
import pandas as pd

from kept_lib.engine.stage_api import StageInputError


def get_table(source: Any, name: str) -> list[dict]:
    """The records of table ``name`` from a NuScenes object or a ``{name: records}`` mapping."""
    if isinstance(source, Mapping):
        if name not in source:
            raise StageInputError(f"nuScenes table {name!r} is missing (have {sorted(source)})")
        return source[name]
    try:
        return getattr(source, name)
    except AttributeError:
        raise StageInputError(f"nuScenes table {name!r} is missing from {type(source).__name__}") from None


def column(records: list[dict], field: str, table: str) -> list:
    try:
        return [r[field] for r in records]
    except KeyError:
        raise StageInputError(f"nuScenes table {table!r}: a record has no field {field!r}") from None


def object_array(values) -> np.ndarray:
    """An object array of Python strings (pandas 3 would otherwise infer slower Arrow-backed strings)."""
    return np.array(values, dtype=object)


def float_rows(records: list[dict], rows: np.ndarray, field: str, width: int, table: str) -> np.ndarray:
    """``(len(rows), width)`` float64 array of a list field, converting only the rows needed."""
    try:
        # fromiter over the flattened lists: ~2x faster than np.array on a list of lists
        flat = np.fromiter(chain.from_iterable([records[i][field] for i in rows]), dtype=np.float64,
                           count=len(rows) * width)
    except (KeyError, ValueError, TypeError):
        raise StageInputError(f"nuScenes table {table!r}: field {field!r} missing or not {width} numbers") from None
    return flat.reshape(len(rows), width)


def check_finite(values: np.ndarray, tokens: np.ndarray, table: str, where: Callable[[int], str] | None = None,
                  fields: str = "translation/rotation") -> None:
    """Raise naming the first record whose values are NaN or infinite (or whose quaternion has norm 0).

    Args:
        values: ``(M, W)`` converted values of the records ``tokens``.
        tokens: ``(M,)`` their tokens.
        table: the table name.
        where: row -> extra context for the message (e.g. the scene).
        fields: the field names in the message.
    """
    bad = ~np.isfinite(values).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        extra = f" ({where(i)})" if where else ""
        raise StageInputError(
            f"{table} {tokens[i]!r}{extra}: {fields} has a non-finite value {values[i].tolist()} "
            f"({int(bad.sum())} such {table} record(s))"
        )


def token_index(values) -> pd.Index:
    return pd.Index(object_array(values), dtype=object)


def lookup_tokens(index: pd.Index, tokens: np.ndarray, what: str, table: str) -> np.ndarray:
    """Positions of ``tokens`` in ``index``; a dangling token raises naming it and the table."""
    pos = token_positions(index, tokens)
    if (pos < 0).any():
        bad = tokens[np.flatnonzero(pos < 0)[0]]
        raise StageInputError(f"{what} {bad!r} not found in table {table!r}")
    return pos


def nonzero_norm(q: np.ndarray) -> np.ndarray:
    """Quaternions with a zero norm (no rotation can be derived) replaced by NaN, for :func:`check_finite`."""
    return np.where(np.linalg.norm(q, axis=1, keepdims=True) > 0, q, np.nan)


def token_positions(index: pd.Index, tokens: np.ndarray) -> np.ndarray:
    # The target must be an object Index too: given a bare object array, pandas 3 first infers and
    # converts it to Arrow strings, which costs 5x the lookup itself on trainval-sized tables.
    return index.get_indexer(pd.Index(tokens, dtype=object))

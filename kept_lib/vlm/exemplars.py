"""Which retrieved kb clips become a query's in-context exemplars: one rule for Stage C and predict.

Stage C builds its training prompts and ``predict`` its inference prompts with the same
``choose_exemplars``, so a model is trained on exactly the exemplar choice it sees at inference:

- neighbours are taken in retrieval order (best first) from ``retrieve/<subset>.parquet``;
- a neighbour whose future has a non-finite value (a partial future at the end of its scene) is skipped:
  its trajectory cannot be written in the output contract;
- a neighbour from the query's own scene is an error (the retrieval leaked; the retrieve stage excludes
  the query's scene), never silently dropped;
- fewer than K usable neighbours is an error naming the clip.

How the chosen rows are written into the messages is the prompt builder's business
(``kept_lib.vlm.prompts.build_messages``); this module only chooses them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from kept_lib.engine.stage_api import StageInputError

#: Columns of a kb row the rule reads.
EXEMPLAR_COLUMNS = ("clip_id", "scene_name", "fut_x", "fut_y", "fut_speed")


@dataclass(frozen=True)
class ExemplarChoice:
    """Per query (input order), the chosen kb rows, and how many neighbours were skipped."""

    rows: list[list[dict[str, Any]]]
    skipped_invalid_future: int

    @property
    def ids(self) -> list[list[str]]:
        """The chosen kb clip ids per query."""
        return [[str(r["clip_id"]) for r in rows] for rows in self.rows]


def has_finite_future(row: Mapping[str, Any]) -> bool:
    """Whether every future value (fut_x, fut_y, fut_speed) of a clip row is finite (the skip rule)."""
    fut = np.concatenate([np.asarray(row[c], dtype=np.float64).reshape(-1) for c in ("fut_x", "fut_y", "fut_speed")])
    return bool(fut.size and np.isfinite(fut).all())


def choose_exemplars(
    queries: Sequence[Mapping[str, Any]],
    retrieval: Any,
    kb: Any,
    k: int,
    where: str = "retrieve",
) -> ExemplarChoice:
    """The first K usable retrieved neighbours of every query.

    Args:
        queries: query clip rows (``clip_id``, ``scene_name``), in the order wanted.
        retrieval: the retrieve table (DataFrame with ``clip_id``, ``neighbor_ids`` best first); ignored when k == 0.
        kb: the kb clips the ids point to (DataFrame with ``EXEMPLAR_COLUMNS`` and whatever the prompt needs).
        k: exemplars per query (0: none).
        where: the retrieve file's name for error messages, e.g. ``retrieve/test.parquet``.

    Returns:
        ``ExemplarChoice``: per query the K chosen kb rows (dicts), and the number of neighbours skipped for
        a non-finite future.

    Raises:
        StageInputError: a missing table or column, a query without a retrieval row, a neighbour not in
            the kb, a neighbour from the query's own scene, or fewer than K usable neighbours.
    """
    if k == 0:
        return ExemplarChoice([[] for _ in queries], 0)
    if retrieval is None or kb is None:
        raise StageInputError(f"top_k = {k} > 0 needs the retrieve table ({where}) and the kb clips")
    for table, name, cols in ((retrieval, where, ("clip_id", "neighbor_ids")), (kb, "clips/kb.parquet", EXEMPLAR_COLUMNS)):
        missing = [c for c in cols if c not in table.columns]
        if missing:
            raise StageInputError(f"{name} lacks columns {missing}")
    neighbours: dict[str, list[str]] = {}
    for cid, ids in zip(retrieval["clip_id"].astype(str), retrieval["neighbor_ids"]):
        neighbours.setdefault(cid, [str(i) for i in ids])  # first row wins, as before
    kb_rows = {str(r["clip_id"]): r for r in kb.to_dict("records")}
    out, skipped = [], 0
    for q in queries:
        cid = str(q["clip_id"])
        if "scene_name" not in q:
            raise StageInputError(f"clip {cid!r} has no scene_name: the own-scene check needs it")
        own = str(q["scene_name"])
        if cid not in neighbours:
            raise StageInputError(f"{where} has no retrieval row for clip_id {cid!r}")
        ids = neighbours[cid]
        chosen: list[dict[str, Any]] = []
        for nid in ids:
            row = kb_rows.get(nid)
            if row is None:
                raise StageInputError(f"{where}: neighbour {nid!r} of {cid!r} is not in the kb clips (clips/kb.parquet)")
            if str(row["scene_name"]) == own:
                raise StageInputError(f"{where}: clip {cid!r} retrieved {nid!r} from its own scene {own!r} (leak)")
            if not has_finite_future(row):
                skipped += 1
                continue
            chosen.append(row)
            if len(chosen) == k:
                break
        if len(chosen) < k:
            raise StageInputError(
                f"{where}: clip {cid!r} has {len(chosen)} usable neighbour(s) (neighbor_ids {len(ids)}, "
                f"skipped for invalid futures so far {skipped}) but top_k = {k}"
            )
        out.append(chosen)
    return ExemplarChoice(out, skipped)

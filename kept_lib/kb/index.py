"""The knowledge base: a searcher over kb-clip embeddings, plus clip ids, scenes and futures; save/load.

Global id ``i`` is row ``i`` of ``embeddings.npy`` and ``items.parquet`` (clip_id, scene_name, fut_x,
fut_y, fut_speed), and is the hnswlib label. A saved index is a folder:

    metadata.json    format, version, strategy, dim, count, parameters, and sha256 + size of every file
    embeddings.npy   (N, D) float32 unit rows (exact search, k-means-only cells, and the ground truth)
    items.parquet    one row per global id
    centroids.npy, labels.npy, hnsw_*.bin   per strategy (hnswlib's own binary format; never pickle)

``load_index`` verifies every file's size and sha256 *before* handing it to hnswlib (whose loader trusts
its input and can crash or return garbage on a damaged file), then checks shapes, dimension, counts and
each graph's id set, so a corrupt or mismatched index raises ``IndexIntegrityError`` instead of returning
wrong neighbours.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from kept_lib.kb.config import KBConfig
from kept_lib.kb.kmeans import KMeansPartition, normalize_rows
from kept_lib.kb.searcher import Searcher
from kept_lib.kb.strategies import build_searcher, load_searcher, strategy_files
from kept_lib.engine.stage_api import StageInputError
from kept_lib.engine.hashcache import sha256_file  # the store's file hash: one definition for manifests and the index

FORMAT = "kept-kb-index"
FORMAT_VERSION = 1
ITEM_COLUMNS = ("clip_id", "scene_name", "fut_x", "fut_y", "fut_speed")
FUTURE_STEPS = 6  # +0.5 ... +3.0 s


class IndexIntegrityError(StageInputError):
    """A saved index is missing a file, fails its checksum, or disagrees with its metadata."""


@dataclass(frozen=True)
class Neighbours:
    """Top-k neighbours of Q queries, by decreasing similarity.

    Attributes:
        ids: (Q, k) int64 global ids.
        scores: (Q, k) float32 cosine similarity (1 - cosine distance).
        clip_ids: (Q, k) object array of neighbour clip ids.
        scenes: (Q, k) object array of neighbour scene names.
        fut_x, fut_y, fut_speed: (Q, k, 6) float64 neighbour futures in their own t0 frames (m, m/s).
    """

    ids: np.ndarray
    scores: np.ndarray
    clip_ids: np.ndarray
    scenes: np.ndarray
    fut_x: np.ndarray
    fut_y: np.ndarray
    fut_speed: np.ndarray


class KnowledgeBase:
    """A searcher plus what each global id means.

    Args:
        searcher: any ``Searcher`` over ``embeddings``.
        embeddings: (N, D) float32 unit rows; row i is global id i.
        items: N rows with ITEM_COLUMNS, row i describing global id i.
    """

    def __init__(self, searcher: Searcher, embeddings: np.ndarray, items: pd.DataFrame):
        missing = [c for c in ITEM_COLUMNS if c not in items.columns]
        if missing:
            raise ValueError(f"items is missing columns {missing}")
        if len(items) != len(embeddings) or searcher.count != len(embeddings):
            raise ValueError(
                f"items ({len(items)}), embeddings ({len(embeddings)}) and searcher ({searcher.count}) sizes differ"
            )
        self.searcher = searcher
        self.embeddings = embeddings
        self.items = items.reset_index(drop=True)[list(ITEM_COLUMNS)]
        self.clip_ids = self.items["clip_id"].to_numpy(dtype=object)
        self.scene_names = self.items["scene_name"].to_numpy(dtype=object)
        codes, uniques = pd.factorize(self.items["scene_name"])
        self._scene_codes = codes.astype(np.int64)  # (N,) scene index of each global id
        self._scene_index = {name: i for i, name in enumerate(uniques)}
        self._scene_counts = np.bincount(codes, minlength=len(uniques))  # kb clips per scene
        self.fut_x, self.fut_y, self.fut_speed = (_stack_futures(self.items[c], c) for c in ("fut_x", "fut_y", "fut_speed"))

    @property
    def strategy(self) -> str:
        return self.searcher.strategy

    @property
    def dim(self) -> int:
        return int(self.embeddings.shape[1])

    @property
    def count(self) -> int:
        return int(self.embeddings.shape[0])

    def query_one(self, query: np.ndarray, k: int, exclude_scene: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Top-k ids (k,) int64 and sims (k,) float32 of one (D,) query, never from ``exclude_scene``.

        Over-fetch rule: ask the searcher for ``k + n_own`` neighbours, where n_own is the number of kb
        clips of the excluded scene; the searcher returns distinct ids, at most n_own of which can be
        dropped, so exactly k survive (one search, no retry loop). A scene absent from the kb costs nothing.

        Raises:
            ValueError: fewer than k kb clips lie outside the excluded scene.
        """
        code = self._scene_index.get(exclude_scene) if exclude_scene is not None else None
        if code is None:
            return self.searcher.search_one(query, k)
        n_own = int(self._scene_counts[code])
        if self.count - n_own < k:
            raise ValueError(f"only {self.count - n_own} kb clips lie outside scene {exclude_scene!r}; need k={k}")
        ids, sims = self.searcher.search_one(query, k + n_own)
        keep = self._scene_codes[ids] != code
        ids, sims = ids[keep][:k], sims[keep][:k]
        if len(ids) != k:  # impossible for a searcher returning distinct ids; never return fewer silently
            raise RuntimeError(f"scene filter kept {len(ids)} < k={k} neighbours (searcher returned duplicates?)")
        return ids, sims

    def query(self, queries: np.ndarray, k: int, exclude_scenes: Sequence[str | None] | None = None) -> Neighbours:
        """Top-k neighbours of (Q, D) queries; ``exclude_scenes[i]`` is query i's own scene (or None)."""
        queries = np.ascontiguousarray(queries, dtype=np.float32)
        if exclude_scenes is None:
            ids, sims = self.searcher.search(queries, k)
            return self.lookup(ids, sims)
        if len(exclude_scenes) != len(queries):
            raise ValueError(f"exclude_scenes has {len(exclude_scenes)} entries for {len(queries)} queries")
        own = np.array([s is not None and s in self._scene_index for s in exclude_scenes], dtype=bool)
        ids = np.empty((len(queries), k), dtype=np.int64)
        sims = np.empty((len(queries), k), dtype=np.float32)
        free = np.nonzero(~own)[0]
        if len(free):  # scenes absent from the kb (the usual case: subsets are scene-disjoint): batched
            ids[free], sims[free] = self.searcher.search(queries[free], k)
        for i in np.nonzero(own)[0]:
            ids[i], sims[i] = self.query_one(queries[i], k, exclude_scenes[i])
        return self.lookup(ids, sims)

    def lookup(self, ids: np.ndarray, sims: np.ndarray) -> Neighbours:
        """Attach clip ids, scenes and futures to (Q, k) ids."""
        return Neighbours(ids=ids, scores=sims.astype(np.float32), clip_ids=self.clip_ids[ids],
                          scenes=self.scene_names[ids], fut_x=self.fut_x[ids], fut_y=self.fut_y[ids],
                          fut_speed=self.fut_speed[ids])


def _stack_futures(col: pd.Series, name: str) -> np.ndarray:
    try:
        arr = np.stack([np.asarray(v, dtype=np.float64) for v in col]) if len(col) else np.zeros((0, FUTURE_STEPS))
    except ValueError as e:
        raise ValueError(f"items column {name!r} must hold equal-length float lists: {e}") from None
    if arr.ndim != 2 or arr.shape[1] != FUTURE_STEPS:
        raise ValueError(f"items column {name!r} must hold lists of {FUTURE_STEPS} floats, got shape {arr.shape}")
    return arr


# ------------------------------------------------------------------------------------------------ build


def build_knowledge_base(
    embeddings: np.ndarray,
    items: pd.DataFrame,
    config: KBConfig,
    *,
    strategy: str | None = None,
    partition: KMeansPartition | None = None,
) -> KnowledgeBase:
    """Build a knowledge base with ``config``'s parameters.

    Args:
        embeddings: (N, D) embeddings; re-normalised to unit rows (the encoder already normalises).
        items: N rows with ITEM_COLUMNS, aligned with ``embeddings``.
        config: index parameters.
        strategy: override ``config.strategy`` (the ablation builds all four).
        partition: a k-means partition to reuse between the two clustered strategies.
    """
    x = normalize_rows(embeddings)
    searcher = build_searcher(
        strategy or config.strategy, x, n_clusters=config.n_clusters, n_init=config.n_init,
        max_iter=config.max_iter, seed=config.seed, M=config.M, ef_construction=config.ef_construction,
        ef_search=config.ef_search, n_probe=config.n_probe, probe_margin=config.probe_margin,
        num_threads=config.num_threads, partition=partition,
    )
    return KnowledgeBase(searcher, x, items)


# ------------------------------------------------------------------------------------------------ save / load


def save_index(kb: KnowledgeBase, directory: Path) -> dict[str, Any]:
    """Write ``kb`` into ``directory`` (created); metadata.json is written last. Returns the metadata."""
    from importlib.metadata import version

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    np.save(directory / "embeddings.npy", np.ascontiguousarray(kb.embeddings, dtype=np.float32), allow_pickle=False)
    kb.items.to_parquet(directory / "items.parquet", index=False)
    names = ["embeddings.npy", "items.parquet", *kb.searcher.save(directory)]
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "strategy": kb.strategy,
        "dim": kb.dim,
        "count": kb.count,
        "space": "cosine",
        "params": kb.searcher.params(),
        "files": {n: {"sha256": sha256_file(directory / n), "bytes": (directory / n).stat().st_size} for n in names},
        "versions": {"hnswlib": version("hnswlib"), "numpy": np.__version__},
    }
    with open(directory / "metadata.json", "w", encoding="utf-8") as f:
        json.dump(meta, f, indent=2, sort_keys=True)
    return meta


def load_index(directory: Path, *, expected_dim: int | None = None, num_threads: int = -1) -> KnowledgeBase:
    """Load and verify a saved knowledge base.

    Args:
        directory: a folder written by ``save_index``.
        expected_dim: if given, the index's dimension must equal it (e.g. the encoder's embedding size).
        num_threads: threads for batched queries.

    Raises:
        IndexIntegrityError: missing/unlisted file, size or sha256 mismatch, wrong dimension, count or shape,
            or a graph whose ids differ from its metadata.
    """
    directory = Path(directory)
    meta_path = directory / "metadata.json"
    if not meta_path.is_file():
        raise IndexIntegrityError(f"{meta_path} not found: not a saved knowledge-base index")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        strategy, dim, count, params, files = (meta[k] for k in ("strategy", "dim", "count", "params", "files"))
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as e:
        raise IndexIntegrityError(f"{meta_path} is unreadable or incomplete: {e!r}") from None
    if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise IndexIntegrityError(
            f"{meta_path}: format {meta.get('format')!r} v{meta.get('format_version')}, expected {FORMAT!r} v{FORMAT_VERSION}"
        )
    if expected_dim is not None and dim != expected_dim:
        raise IndexIntegrityError(f"{meta_path}: index dimension {dim} != expected {expected_dim}")
    try:
        required = ["embeddings.npy", "items.parquet", *strategy_files(strategy, params)]
    except (ValueError, KeyError) as e:
        raise IndexIntegrityError(f"{meta_path}: bad strategy/params: {e}") from None
    for name in sorted(set(required) | set(files)):
        if Path(name).name != name or name.startswith("."):  # plain names only: never read outside the folder
            raise IndexIntegrityError(f"{meta_path} lists a file outside the index folder: {name!r}")
        path = directory / name
        if name not in files:
            raise IndexIntegrityError(f"{meta_path} lists no checksum for required file {name!r}")
        if not path.is_file():
            raise IndexIntegrityError(f"index file {path} is missing")
        size = path.stat().st_size
        if size != files[name]["bytes"]:
            raise IndexIntegrityError(f"index file {path} has {size} bytes, metadata says {files[name]['bytes']} (truncated?)")
        digest = sha256_file(path)
        if digest != files[name]["sha256"]:
            raise IndexIntegrityError(f"index file {path} fails its sha256 check (corrupt or replaced)")
    try:
        x = np.load(directory / "embeddings.npy", allow_pickle=False)
        if x.shape != (count, dim) or x.dtype != np.float32:
            raise ValueError(f"embeddings.npy is {x.shape} {x.dtype}, metadata says ({count}, {dim}) float32")
        items = pd.read_parquet(directory / "items.parquet")
        if len(items) != count:
            raise ValueError(f"items.parquet has {len(items)} rows, metadata says {count}")
        searcher = load_searcher(strategy, directory, params, x, num_threads=num_threads)
        return KnowledgeBase(searcher, x, items)
    except (ValueError, KeyError, OSError, RuntimeError) as e:
        raise IndexIntegrityError(f"index {directory} is inconsistent: {e}") from None

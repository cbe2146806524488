"""Typed configs of the ``kb`` and ``retrieve`` stages.

Index parameters follow the paper (Section 3.3: k-means, then one cosine HNSW index per cluster with
M=16, ef_construction=200) and the reference code (``retrieving_hnsw.py``: 10 clusters, seed 42,
ef 50). hnswlib's meaning of each parameter: ``ALGO_PARAMS.md`` in the hnswlib repository.
This module imports only pydantic and the standard library.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from kept_lib.engine.config_types import PositiveInt

Strategy = Literal["exact", "kmeans", "hnsw", "kmeans_hnsw"]
STRATEGIES: tuple[str, ...] = ("exact", "kmeans", "hnsw", "kmeans_hnsw")  # Table 5's four rows, in order
SUBSETS: tuple[str, ...] = ("kb", "finetune", "val", "test")  # clips subsets the kb stage embeds
QUERY_SUBSETS: tuple[str, ...] = ("finetune", "val", "test")  # subsets the retrieve stage answers
MAX_TOP_K = 5  # the paper's Table 4/5 go up to Top-5; prompts get long beyond that


class KBConfig(BaseModel):
    """The ``kb`` stage: embed every clip subset with the encoder, index the kb subset."""

    model_config = ConfigDict(extra="forbid")

    strategy: Strategy = "kmeans_hnsw"  # the index saved under index/ and used by `retrieve` (paper's method)
    ablation_strategies: list[Strategy] = Field(
        default_factory=lambda: list(STRATEGIES)
    )  # also built and saved under ablation/<name>/ for the Table 5 benchmark; [] skips them
    n_clusters: int = Field(10, ge=1)  # k-means clusters (reference code: 10); clamped to the kb size for tiny kbs
    n_init: int = Field(10, ge=1)  # sklearn KMeans restarts, best inertia kept (reference refined variants: 10)
    max_iter: int = Field(300, ge=1)  # sklearn KMeans Lloyd iterations per restart (sklearn default)
    seed: int = 42  # KMeans random_state and hnswlib random_seed (reference: 42)
    space: Literal["cosine"] = "cosine"  # embeddings are L2-normalised; the paper's distance is 1 - cos
    M: int = Field(16, ge=2, le=100)  # hnswlib graph out-degree (paper: 16; ALGO_PARAMS.md: reasonable 2-100)
    ef_construction: PositiveInt = 200  # hnswlib build-time candidate list (paper: 200); higher = better graph, slower build
    ef_search: PositiveInt = 50  # hnswlib query candidate list; must be >= k, so queries use max(ef_search, k) (ALGO_PARAMS.md)
    n_probe: int = Field(2, ge=1)  # most clusters searched per query (reference: 1); 2 recovers neighbours across cell borders
    probe_margin: Annotated[float, Field(ge=0, le=2)] | None = 0.1  # probe a further cell only if its centroid cosine is within this of the best (a cosine difference, 0..2)
    # (border queries search both sides, interior ones one cell); None = always probe n_probe cells
    num_threads: int = -1  # hnswlib threads for batched knn_query; -1 = all cores (builds insert on one thread: same bytes every time)
    embed_batch_size: int = Field(16, ge=1)  # clips per encoder forward pass when embedding
    embed_chunk_clips: int = Field(512, ge=1)  # clips per embedding chunk (rounded to a multiple of embed_batch_size): the unit a worker embeds, fixed by the data so any runner writes the same bytes

    @field_validator("num_threads")
    @classmethod
    def _threads(cls, v: int) -> int:
        if v == 0 or v < -1:
            raise ValueError(f"num_threads must be -1 (all cores) or >= 1, got {v}")
        return v

    @field_validator("ablation_strategies")
    @classmethod
    def _unique(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError(f"ablation_strategies has duplicates: {v}")
        return v

    @model_validator(mode="after")
    def _probe_le_clusters(self) -> KBConfig:
        if self.n_probe > self.n_clusters:
            raise ValueError(f"n_probe ({self.n_probe}) cannot exceed n_clusters ({self.n_clusters})")
        return self


class RetrieveConfig(BaseModel):
    """The ``retrieve`` stage: top-K neighbours of every finetune/val/test clip, plus the Table 5 benchmark."""

    model_config = ConfigDict(extra="forbid")

    top_k: int = Field(5, ge=1, le=MAX_TOP_K)  # neighbours stored per clip; consumers slice the first K (paper default K=2, Table 4 sweeps 0-4)
    strategy: Strategy | None = None  # index that answers: None = the kb artifact's main index/ (kb.strategy);
    # a name = index/ if it is that strategy, else ablation/<name>/ (built only if listed in kb.ablation_strategies),
    # so the Table 5 ablation varies this and reuses the kb artifact instead of re-embedding every clip
    ef_search: int | None = Field(None, ge=1)  # query-time override of the kb's ef_search (None = keep); clamped to >= k
    n_probe: int | None = Field(None, ge=1)  # query-time override of the kb's n_probe (None = keep)
    subsets: list[Literal["finetune", "val", "test"]] = Field(
        default_factory=lambda: list(QUERY_SUBSETS)
    )  # query subsets answered, one parquet each
    bench: bool = True  # measure the latency/recall table (latency.parquet/.md) on the real kb
    bench_top_ks: list[int] = Field(default_factory=lambda: [1, 2, 3, 4, 5])  # Table 5 columns
    bench_max_queries: int = Field(2000, ge=1)  # query embeddings timed per (strategy, k), drawn from the query subsets
    bench_warmup: int = Field(200, ge=0)  # untimed queries first, so caches and branch predictors are warm
    bench_seed: int = 0  # which queries are drawn when there are more than bench_max_queries

    @field_validator("bench_top_ks")
    @classmethod
    def _bench_ks(cls, v: list[int]) -> list[int]:
        if not v or any(not 1 <= k <= MAX_TOP_K for k in v):
            raise ValueError(f"bench_top_ks must be a non-empty list of ints in [1, {MAX_TOP_K}], got {v}")
        return sorted(set(v))

    @field_validator("subsets")
    @classmethod
    def _subsets(cls, v: list[str]) -> list[str]:
        if not v or len(set(v)) != len(v):
            raise ValueError(f"subsets must be a non-empty list without duplicates, got {v}")
        return v

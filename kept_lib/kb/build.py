"""Building a kb artifact's indexes: one k-means partition shared by the clustered strategies, then the
main strategy's index (``index/``) and each ablation strategy's (``ablation/<strategy>/``)."""

from __future__ import annotations

import time

import numpy as np
import pandas as pd

from kept_lib.kb.config import KBConfig
from kept_lib.kb.index import KnowledgeBase, build_knowledge_base
from kept_lib.kb.kmeans import KMeansPartition, fit_kmeans

CLUSTERED = ("kmeans", "kmeans_hnsw")  # the strategies built on the k-means partition


def index_folder_name(strategy: str, main_strategy: str) -> str:
    """Where a kb artifact keeps a strategy's index: ``index/`` for ``kb.strategy``, ``ablation/<strategy>/`` else."""
    return "index" if strategy == main_strategy else f"ablation/{strategy}"


def strategies_to_build(cfg: KBConfig) -> list[str]:
    """``kb.strategy`` first, then every other ``kb.ablation_strategies`` entry."""
    return [cfg.strategy] + [s for s in cfg.ablation_strategies if s != cfg.strategy]


def fit_partition(x: np.ndarray, cfg: KBConfig) -> tuple[KMeansPartition, float]:
    """The k-means partition of the kb rows ``x`` (N, D) and the seconds it took."""
    t0 = time.perf_counter()
    partition = fit_kmeans(x, cfg.n_clusters, n_init=cfg.n_init, max_iter=cfg.max_iter, seed=cfg.seed)
    return partition, time.perf_counter() - t0


def build_index(x: np.ndarray, items: pd.DataFrame, cfg: KBConfig, strategy: str, partition: KMeansPartition,
                kmeans_s: float) -> tuple[KnowledgeBase, float]:
    """One strategy's knowledge base over the kb rows, and its build seconds (k-means included where used).

    Args:
        x: (N, D) unit kb embeddings. items: the kb clips' ``ITEM_COLUMNS``. cfg: the kb config.
        strategy: the strategy to build. partition, kmeans_s: ``fit_partition`` output.
    """
    t0 = time.perf_counter()
    kb = build_knowledge_base(x, items, cfg, strategy=strategy, partition=partition)
    return kb, time.perf_counter() - t0 + (kmeans_s if strategy in CLUSTERED else 0.0)

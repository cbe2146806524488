"""KBConfig / RetrieveConfig: paper defaults, forbidden extras, validators that name the field."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from kept_lib.kb.config import KBConfig, RetrieveConfig


def test_defaults_follow_paper_and_reference():
    cfg = KBConfig()
    assert (cfg.n_clusters, cfg.M, cfg.ef_construction, cfg.seed, cfg.space) == (10, 16, 200, 42, "cosine")
    assert cfg.strategy == "kmeans_hnsw"
    assert set(cfg.ablation_strategies) == {"exact", "kmeans", "hnsw", "kmeans_hnsw"}
    assert 1 <= RetrieveConfig().top_k <= 5


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"ef_search": 0}, "ef_search"),
        ({"M": 1}, "M"),
        ({"n_clusters": 0}, "n_clusters"),
        ({"n_probe": 11}, "n_probe"),
        ({"probe_margin": -0.1}, "probe_margin"),
        ({"num_threads": 0}, "num_threads"),
        ({"ablation_strategies": ["hnsw", "hnsw"]}, "ablation_strategies"),
        ({"strategy": "faiss"}, "strategy"),
        ({"bogus": 1}, "bogus"),
    ],
)
def test_kb_config_rejects(kw, field):
    with pytest.raises(ValidationError, match=field):
        KBConfig(**kw)


@pytest.mark.parametrize(
    "kw, field",
    [({"top_k": 0}, "top_k"), ({"top_k": 6}, "top_k"), ({"ef_search": 0}, "ef_search"),
     ({"bench_top_ks": [0, 2]}, "bench_top_ks"), ({"subsets": []}, "subsets"), ({"extra": 1}, "extra")],
)
def test_retrieve_config_rejects(kw, field):
    with pytest.raises(ValidationError, match=field):
        RetrieveConfig(**kw)


def test_config_round_trips_json():
    cfg = KBConfig(n_clusters=3, probe_margin=None, ablation_strategies=[])
    assert KBConfig.model_validate_json(cfg.model_dump_json()) == cfg

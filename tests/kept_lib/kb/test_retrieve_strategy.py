"""``retrieve.strategy``: which index of one kb artifact answers (the Table 5 ablation reuses the kb)."""

from __future__ import annotations

import shutil

import numpy as np
import pandas as pd
import pytest
from _kb_helpers import clips_table, context, fake_embed, small_config, write_clips_artifact
from pydantic import ValidationError

from kept_lib.kb.config import STRATEGIES, RetrieveConfig
from kept_lib.kb.retrieval import select_index_folder
from kept_lib.kb.stage import run_kb_stage, run_retrieve_stage
from kept_lib.kb.tables import read_embeddings
from kept_lib.engine.stage_api import ArtifactView, StageInputError

TABLES = {
    "kb": clips_table("kb", n_scenes=12, per_scene=8, scene_offset=0),
    "finetune": clips_table("finetune", n_scenes=2, per_scene=3, scene_offset=100),
    "val": clips_table("val", n_scenes=3, per_scene=4, scene_offset=200),
    "test": clips_table("test", n_scenes=2, per_scene=3, scene_offset=300),
}


def _build_kb(root, **cfg) -> tuple[ArtifactView, ArtifactView]:
    clips = write_clips_artifact(root, TABLES)
    out = root / "kb_out"
    summary = run_kb_stage(context("kb", small_config(**cfg), {"clips": clips}, out), embed_fn=fake_embed())
    return clips, ArtifactView(stage="kb", key="kb0", path=out, manifest={"summary": summary})


@pytest.fixture(scope="module")
def full_kb(tmp_path_factory):
    """A kb artifact with index/ = kmeans_hnsw and the other three under ablation/ (the default)."""
    return _build_kb(tmp_path_factory.mktemp("kb"))


def _retrieve(clips, kb_view, out, **cfg) -> dict:
    cfg = {"top_k": 3, "bench": False, "subsets": ["val"], **cfg}
    return run_retrieve_stage(context("retrieve", RetrieveConfig(**cfg), {"kb": kb_view, "clips": clips}, out))


def _exact_neighbours(kb_view: ArtifactView, k: int) -> list[list[str]]:
    """Brute-force cosine top k of every val clip over the kb clips of other scenes."""
    kb_ids, kb_emb = read_embeddings(kb_view.path / "embeddings" / "kb.parquet")
    _, val_emb = read_embeddings(kb_view.path / "embeddings" / "val.parquet")
    kb_scenes = np.array([c.split("/")[0] for c in kb_ids])
    out = []
    for q, scene in zip(val_emb, TABLES["val"].scene_name):
        sims = np.where(kb_scenes == scene, -np.inf, kb_emb @ q)
        out.append([kb_ids[j] for j in np.argsort(-sims, kind="stable")[:k]])
    return out


def test_strategy_defaults_to_the_main_index_and_is_validated():
    assert RetrieveConfig().strategy is None
    assert RetrieveConfig(strategy="hnsw").strategy == "hnsw"
    with pytest.raises(ValidationError, match="strategy"):
        RetrieveConfig(strategy="faiss")


@pytest.mark.parametrize("strategy", [None, *STRATEGIES])
def test_each_strategy_is_answered_by_its_own_index(full_kb, tmp_path, strategy):
    clips, kb_view = full_kb
    summary = _retrieve(clips, kb_view, tmp_path / "ret", strategy=strategy)
    answered = strategy or "kmeans_hnsw"  # None: index/, which the kb stage built with kb.strategy
    assert summary["strategy"] == answered and summary["index"]["strategy"] == answered
    assert summary["index_folder"] == ("index" if answered == "kmeans_hnsw" else f"ablation/{answered}")
    assert "ef_search" in summary["index"] if "hnsw" in answered else "ef_search" not in summary["index"]
    df = pd.read_parquet(tmp_path / "ret" / "val.parquet")
    assert not any(s in set(nb) for s, nb in zip(df.scene_name, df.neighbor_scenes))
    if answered == "exact":  # the exact index gives the brute-force answer, own scene excluded
        assert df.neighbor_ids.map(list).tolist() == _exact_neighbours(kb_view, 3)


def test_the_benchmark_still_covers_every_index_when_an_ablation_one_answers(full_kb, tmp_path):
    clips, kb_view = full_kb
    summary = _retrieve(clips, kb_view, tmp_path / "ret", strategy="hnsw", bench=True, bench_top_ks=[1, 2],
                        bench_max_queries=10, bench_warmup=0)
    assert summary["strategy"] == "hnsw"
    assert list(summary["latency"]) == list(STRATEGIES)  # index/ (kmeans_hnsw) included, in Table 5 order
    lat = pd.DataFrame(summary["latency_table"])
    assert set(lat.strategy) == set(STRATEGIES) and (lat[lat.strategy == "exact"].recall_at_k == 1.0).all()


def test_a_strategy_the_kb_did_not_build_is_a_clear_error(tmp_path):
    clips, kb_view = _build_kb(tmp_path, strategy="hnsw", ablation_strategies=["kmeans"])
    assert select_index_folder(kb_view, "hnsw") == kb_view.path.resolve() / "index"  # index/ is that strategy
    assert _retrieve(clips, kb_view, tmp_path / "r1", strategy="kmeans")["index_folder"] == "ablation/kmeans"
    with pytest.raises(StageInputError, match=r"retrieve\.strategy='exact'.*\['hnsw', 'kmeans'\].*kb\.ablation_strategies"):
        _retrieve(clips, kb_view, tmp_path / "r2", strategy="exact")


def test_an_ablation_folder_holding_another_strategy_is_refused(tmp_path):
    clips, kb_view = _build_kb(tmp_path, ablation_strategies=["hnsw"])
    shutil.copytree(kb_view.path / "ablation" / "hnsw", kb_view.path / "ablation" / "exact")  # a mislabelled folder
    with pytest.raises(StageInputError, match="holds a hnsw index, not the exact"):
        _retrieve(clips, kb_view, tmp_path / "ret", strategy="exact")


def test_an_ablation_folder_that_is_a_symlink_out_of_the_artifact_is_refused(tmp_path):
    """An index a planted link leads to (outside the kb artifact, in no manifest) is never loaded (issue 36.3)."""
    clips, kb_view = _build_kb(tmp_path, ablation_strategies=["hnsw"])
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(kb_view.path / "ablation" / "hnsw", elsewhere)
    (kb_view.path / "ablation" / "exact").symlink_to(elsewhere)
    with pytest.raises(StageInputError, match=r"path 'ablation/exact' resolves to .*elsewhere, outside kb artifact kb0"):
        _retrieve(clips, kb_view, tmp_path / "ret", strategy="exact")

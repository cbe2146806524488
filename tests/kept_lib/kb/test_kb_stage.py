"""The kb and retrieve stages on hand-built artifacts with an injected embedding function."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from _kb_helpers import clips_table, context, fake_embed, small_config, write_clips_artifact

from kept_lib.kb.config import RetrieveConfig
from kept_lib.kb.index import load_index
from kept_lib.kb.stage import run_kb_stage, run_retrieve_stage
from kept_lib.kb.tables import read_embeddings
from kept_lib.engine.stage_api import ArtifactView, StageInputError


def _tables(leak_val_scene: bool = False) -> dict[str, pd.DataFrame]:
    t = {
        "kb": clips_table("kb", n_scenes=12, per_scene=8, scene_offset=0),
        "finetune": clips_table("finetune", n_scenes=4, per_scene=5, scene_offset=100),
        "val": clips_table("val", n_scenes=3, per_scene=4, scene_offset=200),
        "test": clips_table("test", n_scenes=3, per_scene=4, scene_offset=300),
    }
    if leak_val_scene:  # val clips from kb scenes: their nearest neighbours are own-scene kb clips
        t["val"] = clips_table("val", n_scenes=3, per_scene=4, scene_offset=0)
    return t


def _run_kb(tmp_path, tables, **cfg):
    clips = write_clips_artifact(tmp_path, tables)
    out = tmp_path / "kb_out"
    ctx = context("kb", small_config(**cfg), {"clips": clips}, out)
    summary = run_kb_stage(ctx, embed_fn=fake_embed())
    return clips, ArtifactView(stage="kb", key="kb0", path=out, manifest={"summary": summary}), summary


def test_kb_stage_writes_embeddings_and_indexes(tmp_path):
    tables = _tables()
    _, kb_view, summary = _run_kb(tmp_path, tables)
    json.dumps(summary)  # manifest-ready
    assert summary["counts"] == {"kb": 96, "finetune": 20, "val": 12, "test": 12}
    assert summary["dim"] == 128 and sum(summary["cluster_sizes"]) == 96
    assert set(summary["build_seconds"]) == {"exact", "kmeans", "hnsw", "kmeans_hnsw"}
    for subset, df in tables.items():
        ids, emb = read_embeddings(kb_view.path / "embeddings" / f"{subset}.parquet")
        assert ids == df.clip_id.tolist() and emb.shape == (len(df), 128) and emb.dtype == np.float32
        np.testing.assert_allclose(emb, fake_embed()(df), atol=1e-6)
    kb = load_index(kb_view.path / "index", expected_dim=128)
    assert kb.strategy == "kmeans_hnsw" and kb.count == 96
    assert {p.name for p in (kb_view.path / "ablation").iterdir()} == {"exact", "kmeans", "hnsw"}
    schema = pq.read_schema(kb_view.path / "embeddings" / "kb.parquet")
    assert str(schema.field("embedding").type) == "list<element: float>"


def test_retrieve_stage_outputs_and_latency_table(tmp_path):
    clips, kb_view, _ = _run_kb(tmp_path, _tables())
    ctx = context("retrieve", RetrieveConfig(top_k=3, bench_max_queries=30, bench_warmup=5, bench_top_ks=[1, 2]),
                  {"kb": kb_view, "clips": clips}, tmp_path / "ret")
    summary = run_retrieve_stage(ctx)
    json.dumps(summary)
    for subset, n in (("finetune", 20), ("val", 12), ("test", 12)):
        df = pd.read_parquet(tmp_path / "ret" / f"{subset}.parquet")
        assert len(df) == n and summary["subsets"][subset]["clips"] == n
        assert df.neighbor_ids.map(len).eq(3).all() and df.neighbor_fut_x.map(len).eq(3).all()
        assert all(len(t) == 6 for row in df.neighbor_fut_speed for t in row)
        assert not any("latency" in c for c in df.columns)  # timings are no content (the summary's)
        assert summary["subsets"][subset]["latency_us_p50"] > 0
        assert all(np.all(np.diff(s) <= 1e-6) for s in df.neighbor_scores)
        assert not any(s in set(nb) for s, nb in zip(df.scene_name, df.neighbor_scenes))
        # the future of a neighbour is the kb clip's own future
        kb_clips = _tables()["kb"].set_index("clip_id")
        r = df.iloc[0]
        np.testing.assert_allclose(r.neighbor_fut_x[0], kb_clips.loc[r.neighbor_ids[0], "fut_x"])
    assert sorted(p.name for p in (tmp_path / "ret").iterdir()) == ["finetune.parquet", "test.parquet", "val.parquet"]
    lat = pd.DataFrame(summary["latency_table"])
    assert set(lat.strategy) == {"exact", "kmeans", "hnsw", "kmeans_hnsw"} and set(lat.k) == {1, 2}
    assert (lat[lat.strategy == "exact"].recall_at_k == 1.0).all() and (lat.p50_us > 0).all()
    assert set(summary["latency"]) == set(lat.strategy)


def test_retrieve_never_returns_own_scene_even_when_it_is_nearest(tmp_path):
    tables = _tables(leak_val_scene=True)
    clips, kb_view, _ = _run_kb(tmp_path, tables)
    ctx = context("retrieve", RetrieveConfig(top_k=5, bench=False, subsets=["val"]),
                  {"kb": kb_view, "clips": clips}, tmp_path / "ret")
    summary = run_retrieve_stage(ctx)
    df = pd.read_parquet(tmp_path / "ret" / "val.parquet")
    assert summary["subsets"]["val"]["own_scene_neighbours"] == 0
    assert df.neighbor_ids.map(len).eq(5).all()
    assert not any(s in set(nb) for s, nb in zip(df.scene_name, df.neighbor_scenes))
    # without the filter, own-scene kb clips would have been the top hits (the leak is real)
    kb = load_index(kb_view.path / "index")
    _, emb = read_embeddings(kb_view.path / "embeddings" / "val.parquet")
    unfiltered = kb.query(emb, 5)
    assert any(s in set(nb) for s, nb in zip(df.scene_name, unfiltered.scenes))


def test_kb_stage_bad_inputs(tmp_path):
    tables = _tables()
    tables["kb"] = tables["kb"].drop(columns=["fut_speed"])
    clips = write_clips_artifact(tmp_path / "a", tables)
    with pytest.raises(StageInputError, match="fut_speed"):
        run_kb_stage(context("kb", small_config(), {"clips": clips}, tmp_path / "o1"), embed_fn=fake_embed())
    clips = write_clips_artifact(tmp_path / "b", _tables())
    with pytest.raises(StageInputError, match="shape"):
        run_kb_stage(context("kb", small_config(), {"clips": clips}, tmp_path / "o2"),
                     embed_fn=lambda df: np.ones((len(df), 128 if len(df) == 96 else 64), dtype=np.float32))
    with pytest.raises(StageInputError, match="zero or non-finite"):
        run_kb_stage(context("kb", small_config(), {"clips": clips}, tmp_path / "o3"),
                     embed_fn=lambda df: np.zeros((len(df), 128), dtype=np.float32))
    with pytest.raises(StageInputError, match="clips"):
        run_kb_stage(context("kb", small_config(), {}, tmp_path / "o4"), embed_fn=fake_embed())


def test_retrieve_refuses_corrupt_index(tmp_path):
    clips, kb_view, _ = _run_kb(tmp_path, _tables(), ablation_strategies=[])
    f = kb_view.path / "index" / "centroids.npy"
    raw = bytearray(f.read_bytes())
    raw[-1] ^= 0xFF
    f.write_bytes(bytes(raw))
    with pytest.raises(StageInputError, match="sha256"):
        run_retrieve_stage(context("retrieve", RetrieveConfig(bench=False), {"kb": kb_view, "clips": clips},
                                   tmp_path / "ret"))


def test_empty_query_subset_is_fine(tmp_path):
    tables = _tables()
    tables["test"] = tables["test"].iloc[:0]
    clips, kb_view, summary = _run_kb(tmp_path, tables, ablation_strategies=[])
    assert summary["counts"]["test"] == 0
    ctx = context("retrieve", RetrieveConfig(top_k=2, bench_max_queries=10, bench_warmup=0, bench_top_ks=[1]),
                  {"kb": kb_view, "clips": clips}, tmp_path / "ret")
    out = run_retrieve_stage(ctx)
    assert out["subsets"]["test"]["clips"] == 0 and len(pd.read_parquet(tmp_path / "ret" / "test.parquet")) == 0
    assert list(out["latency"]) == ["kmeans_hnsw"]


def test_embedding_chunks_are_fixed_by_the_data_and_aligned_to_batches():
    from kept_lib.kb.embedding import chunk_slices

    for n in (0, 1, 15, 16, 17, 511, 512, 513, 5000):
        for chunk, batch in ((512, 16), (100, 16), (8, 16), (1, 1)):
            slices = chunk_slices(n, chunk, batch)
            covered = [i for sl in slices for i in range(sl.start, sl.stop)]
            assert covered == list(range(n))  # contiguous, in order, every clip once
            assert all(sl.start % batch == 0 for sl in slices)  # a chunk starts on a batch boundary
            assert all(sl.stop - sl.start == slices[0].stop - slices[0].start for sl in slices[:-1])

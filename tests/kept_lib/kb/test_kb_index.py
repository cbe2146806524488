"""Knowledge base: save/load round trip, integrity checks, own-scene exclusion, lookups."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest
from _kb_helpers import clustered, items_for, small_config

from kept_lib.engine.stage_api import StageInputError
from kept_lib.kb.exact import ExactSearcher
from kept_lib.kb.index import IndexIntegrityError, KnowledgeBase, build_knowledge_base, load_index, save_index, sha256_file

STRATS = ["exact", "kmeans", "hnsw", "kmeans_hnsw"]


@pytest.fixture(scope="module")
def corpus():
    x, q = clustered(1200, 100, seed=11)
    return x, q, items_for(len(x), n_scenes=30, seed=1)


@pytest.fixture(scope="module")
def saved(corpus, tmp_path_factory):
    x, q, items = corpus
    out = {}
    for s in STRATS:
        kb = build_knowledge_base(x, items, small_config(), strategy=s)
        d = tmp_path_factory.mktemp(s)
        save_index(kb, d)
        out[s] = (kb, d)
    return out


@pytest.mark.parametrize("strategy", STRATS)
def test_round_trip_identical_results(corpus, saved, strategy):
    x, q, items = corpus
    kb, d = saved[strategy]
    loaded = load_index(d, expected_dim=128)
    assert loaded.strategy == strategy and loaded.count == len(x) and loaded.dim == 128
    for k in (1, 5):
        a, b = kb.searcher.search(q, k), loaded.searcher.search(q, k)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        for i in range(0, len(q), 10):
            np.testing.assert_array_equal(kb.searcher.search_one(q[i], k)[0], loaded.searcher.search_one(q[i], k)[0])
    p0, p1 = kb.searcher.params(), loaded.searcher.params()
    assert {k: v for k, v in p0.items() if k != "inertia"} == {k: v for k, v in p1.items() if k != "inertia"}
    pd.testing.assert_frame_equal(kb.items, loaded.items)


def test_metadata_lists_every_file_with_sha256(saved):
    _, d = saved["kmeans_hnsw"]
    meta = json.loads((d / "metadata.json").read_text())
    assert meta["dim"] == 128 and meta["count"] == 1200 and meta["strategy"] == "kmeans_hnsw"
    on_disk = {p.name for p in d.iterdir()} - {"metadata.json"}
    assert set(meta["files"]) == on_disk
    assert sum(n.startswith("hnsw_cell_") for n in on_disk) == meta["params"]["n_clusters"]
    for name, info in meta["files"].items():
        assert info["sha256"] == sha256_file(d / name) and info["bytes"] == (d / name).stat().st_size


def _copy(saved, strategy, tmp_path):
    dst = tmp_path / "idx"
    shutil.copytree(saved[strategy][1], dst)
    return dst


def _rehash(d):
    meta = json.loads((d / "metadata.json").read_text())
    for name in meta["files"]:
        meta["files"][name] = {"sha256": sha256_file(d / name), "bytes": (d / name).stat().st_size}
    (d / "metadata.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("target", ["hnsw_cell_0001.bin", "centroids.npy", "embeddings.npy", "items.parquet"])
def test_flipped_byte_is_detected(saved, tmp_path, target):
    d = _copy(saved, "kmeans_hnsw", tmp_path)
    raw = bytearray((d / target).read_bytes())
    raw[len(raw) // 2] ^= 0x01
    (d / target).write_bytes(bytes(raw))
    with pytest.raises(IndexIntegrityError, match="sha256"):
        load_index(d)


def test_truncated_and_missing_files_are_detected(saved, tmp_path):
    d = _copy(saved, "hnsw", tmp_path)
    raw = (d / "hnsw_global.bin").read_bytes()
    (d / "hnsw_global.bin").write_bytes(raw[: len(raw) - 100])
    with pytest.raises(IndexIntegrityError, match="truncated"):
        load_index(d)
    (d / "hnsw_global.bin").unlink()
    with pytest.raises(IndexIntegrityError, match="missing"):
        load_index(d)
    (d / "metadata.json").unlink()
    with pytest.raises(IndexIntegrityError, match="metadata.json"):
        load_index(d)


def test_unreadable_metadata(saved, tmp_path):
    d = _copy(saved, "exact", tmp_path)
    (d / "metadata.json").write_text("{not json")
    with pytest.raises(IndexIntegrityError, match="unreadable"):
        load_index(d)


def test_wrong_dimension(saved, tmp_path):
    with pytest.raises(IndexIntegrityError, match="dimension 128 != expected 64"):
        load_index(saved["kmeans"][1], expected_dim=64)
    # a consistently re-checksummed file of the wrong shape is still refused
    d = _copy(saved, "kmeans", tmp_path)
    x = np.load(d / "embeddings.npy")
    np.save(d / "embeddings.npy", np.ascontiguousarray(x[:, :64]))
    _rehash(d)
    with pytest.raises(IndexIntegrityError, match=r"\(1200, 128\)"):
        load_index(d)


def test_swapped_graphs_never_give_wrong_neighbours(saved, tmp_path):
    """Swap two cells' graph files and fix the checksums: the id-set check still refuses the index."""
    d = _copy(saved, "kmeans_hnsw", tmp_path)
    a, b = d / "hnsw_cell_0000.bin", d / "hnsw_cell_0001.bin"
    ra, rb = a.read_bytes(), b.read_bytes()
    a.write_bytes(rb)
    b.write_bytes(ra)
    _rehash(d)
    with pytest.raises(IndexIntegrityError, match="hnsw_cell_000"):
        load_index(d)


def test_integrity_error_is_a_stage_input_error():
    assert issubclass(IndexIntegrityError, StageInputError)


# ------------------------------------------------------------------------------------------- own-scene exclusion


@pytest.mark.parametrize("strategy", STRATS)
def test_own_scene_never_retrieved_and_k_guaranteed(corpus, saved, strategy):
    x, _, items = corpus
    kb = saved[strategy][0]
    rng = np.random.RandomState(4)
    for i in rng.choice(len(x), 40, replace=False):
        scene = items.scene_name[i]
        for k in (1, 5):
            ids, sims = kb.query_one(x[i], k, exclude_scene=scene)  # the query IS a kb row of that scene
            assert len(ids) == k == len(set(ids.tolist()))
            assert not (items.scene_name.to_numpy()[ids] == scene).any()
            assert np.all(np.diff(sims) <= 1e-6)
    if strategy == "exact":  # exact + filter == exact search over the other scenes
        i = 17
        mask = items.scene_name.to_numpy() != items.scene_name[i]
        others = np.nonzero(mask)[0]
        want = others[np.argsort(-(x[others] @ x[i]))[:5]]
        np.testing.assert_array_equal(kb.query_one(x[i], 5, items.scene_name[i])[0], want)


def test_dominant_scene_and_too_few_others():
    """A scene holding almost the whole kb: the over-fetch still yields k, or a clear error."""
    x, q = clustered(300, 5, seed=2)
    items = items_for(300, n_scenes=1)
    items.loc[:5, "scene_name"] = "other"  # 6 clips elsewhere, 294 in scene-0000
    for strategy in STRATS:
        kb = build_knowledge_base(x, items, small_config(n_clusters=3), strategy=strategy)
        ids, _ = kb.query_one(q[0], 5, exclude_scene="scene-0000")
        assert set(ids.tolist()) <= set(range(6)) and len(ids) == 5
        with pytest.raises(ValueError, match="only 6 kb clips lie outside"):
            kb.query_one(q[0], 7, exclude_scene="scene-0000")


def test_batched_query_with_exclusion_matches_single(corpus, saved):
    x, q, items = corpus
    kb = saved["kmeans_hnsw"][0]
    scenes = [items.scene_name[i] if i % 3 else None for i in range(50)] + ["not-in-kb"] * 10
    nb = kb.query(x[:60], 3, exclude_scenes=scenes)
    for i in range(60):
        np.testing.assert_array_equal(nb.ids[i], kb.query_one(x[i], 3, scenes[i])[0])
        assert scenes[i] not in set(nb.scenes[i])
    # lookups line up with the items table
    j = nb.ids[0, 0]
    assert nb.clip_ids[0, 0] == items.clip_id[j]
    np.testing.assert_allclose(nb.fut_speed[0, 0], items.fut_speed[j])
    assert nb.fut_x.shape == (60, 3, 6)


def test_knowledge_base_rejects_misaligned_items(corpus):
    x, _, items = corpus
    with pytest.raises(ValueError, match="sizes differ"):
        KnowledgeBase(ExactSearcher(x), x, items.iloc[:10])
    with pytest.raises(ValueError, match="missing columns"):
        KnowledgeBase(ExactSearcher(x), x, items.drop(columns=["fut_y"]))


def test_metadata_cannot_point_outside_the_folder(saved, tmp_path):
    d = _copy(saved, "exact", tmp_path)
    meta = json.loads((d / "metadata.json").read_text())
    meta["files"]["../escape.npy"] = {"sha256": "0" * 64, "bytes": 1}
    (d / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(IndexIntegrityError, match="outside the index folder"):
        load_index(d)


@pytest.mark.parametrize("strategy", ["hnsw", "kmeans_hnsw"])
def test_rebuilding_with_every_core_writes_the_same_bytes(corpus, tmp_path, strategy):
    # kb.num_threads=-1 (the default) must not reach the graph build: multi-threaded hnswlib inserts in
    # thread-timing order, so each rebuild of one key would write other graph bytes
    x, _, items = corpus
    digests = []
    for attempt in range(3):
        folder = tmp_path / str(attempt)
        save_index(build_knowledge_base(x, items, small_config(num_threads=-1), strategy=strategy), folder)
        digests.append({p.name: sha256_file(p) for p in sorted(folder.iterdir())})
    assert digests[0] == digests[1] == digests[2]
    assert any(name.startswith("hnsw_") for name in digests[0])  # the graphs themselves are compared

"""The kb parquet tables: embeddings round trip."""

from __future__ import annotations

import numpy as np

from kept_lib.kb.tables import read_embeddings, write_embeddings


def test_embeddings_parquet_round_trip(tmp_path):
    emb = np.random.RandomState(0).rand(5, 7).astype(np.float32)
    write_embeddings(tmp_path / "e.parquet", list("abcde"), emb)
    ids, back = read_embeddings(tmp_path / "e.parquet")
    assert ids == list("abcde")
    np.testing.assert_array_equal(back, emb)

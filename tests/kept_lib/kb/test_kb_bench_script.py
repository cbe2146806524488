"""bench/bench_kb.py runs end to end on a tiny synthetic dataset and a kb embeddings file."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pandas as pd
import pytest
from _kb_helpers import clustered

from kept_lib.kb.tables import write_embeddings

SCRIPT = Path(__file__).resolve().parents[3] / "bench" / "bench_kb.py"


def _load():
    spec = importlib.util.spec_from_file_location("bench_kb", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_bench_script_tiny(tmp_path):
    x, _ = clustered(400, 0, seed=3)
    emb_path = tmp_path / "kbart" / "embeddings" / "kb.parquet"
    write_embeddings(emb_path, [f"c{i}" for i in range(len(x))], x)
    df = _load().main(["--sizes", "500", "--queries", "20", "--kb-embeddings", str(emb_path), "--n-init", "1",
                       "--top-ks", "1,2", "--warmup", "2", "--max-seconds", "0.05", "--batch-seconds", "0.01", "--out", str(tmp_path / "out")])
    assert set(df.dataset) == {"kb (kbart)", "synthetic 500"}
    t5 = df[df.kind == "table5"]
    assert len(t5) == 2 * 4 * 2  # datasets x strategies x k
    assert (df.kind == "sweep").any()
    assert (tmp_path / "out" / "bench_kb.md").read_text().count("k-means & HNSW") >= 2
    pd.read_parquet(tmp_path / "out" / "bench_kb.parquet")

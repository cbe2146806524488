"""``run.task_runner=dask``: the same artifacts (keys and content) as the sequential runner.

``kept run --until kb`` on the smoke world, once sequentially and once on a local 2-worker Dask cluster
(DaskTaskRunner), in separate stores. The task runner is not in any key, so every key must agree; the
clip tables must be equal and the embeddings allclose, and the Dask run must really have sharded.
(predict's sharded path is checked without Dask in tests/kept_lib/vlm/test_vlm_predict_sharded.py: the
smoke run up to predict trains three LoRA stages, too long for this test.)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from test_pipeline_smoke import kept, last_run

pytestmark = [pytest.mark.slow, pytest.mark.prefect]

UNTIL_KB = ["dataset", "split", "clips", "encoder", "kb"]


def _manifest(store: Path, stage: str, key: str) -> dict:
    return json.loads((store / stage / key / "manifest.json").read_text())


def test_dask_runner_gives_the_sequential_artifacts(tmp_path):
    from kept_lib.kb.stage import read_embeddings

    seq, dsk = tmp_path / "seq", tmp_path / "dask"
    kept(seq, tmp_path / "prefect_seq", "run", "--until", "kb")
    kept(dsk, tmp_path / "prefect_dask", "run", "--until", "kb", "run.task_runner=dask", "run.dask_workers=2")
    a, b = last_run(seq), last_run(dsk)
    assert list(a) == list(b) == UNTIL_KB
    assert {s: r["key"] for s, r in a.items()} == {s: r["key"] for s, r in b.items()}
    assert all(r["status"] == "computed" for r in b.values())

    clips_key, kb_key = a["clips"]["key"], a["kb"]["key"]
    assert _manifest(dsk, "clips", clips_key)["summary"]["shards"] > 1
    assert _manifest(seq, "clips", clips_key)["summary"]["shards"] == 1
    assert _manifest(dsk, "kb", kb_key)["summary"]["embed_shards"] > 1
    for f in sorted((seq / "clips" / clips_key).glob("*.parquet")):
        pd.testing.assert_frame_equal(pd.read_parquet(f), pd.read_parquet(dsk / "clips" / clips_key / f.name),
                                      check_exact=True, obj=f.name)
    for f in sorted((seq / "kb" / kb_key / "embeddings").glob("*.parquet")):
        ids_a, emb_a = read_embeddings(f)
        ids_b, emb_b = read_embeddings(dsk / "kb" / kb_key / "embeddings" / f.name)
        assert ids_a == ids_b
        np.testing.assert_allclose(emb_a, emb_b, rtol=0, atol=1e-5)

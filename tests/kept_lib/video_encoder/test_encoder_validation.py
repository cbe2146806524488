"""The per-epoch validation retrieval probe scores what the kb stage's embedding gives."""

from __future__ import annotations

import numpy as np
import pytest
from _encoder_helpers import single_torch_thread, tiny_train_config, write_world

from kept_lib.engine.stage_api import StageInputError
from kept_lib.video_encoder.embed import embed_clips_with
from kept_lib.video_encoder.model import _create_tfsf
from kept_lib.video_encoder.quality import effective_rank, futures, knn_future_ade
from kept_lib.video_encoder.validation import RetrievalProbe

__all__ = ["single_torch_thread"]  # autouse fixture: one torch thread per test


def test_retrieval_probe_equals_the_embedding_path(tmp_path):
    """The per-epoch probe scores exactly what embed_clips (the kb stage's embedding) would give."""
    root, clips = write_world(tmp_path, scenes=4)
    queries, db = clips[clips.scene_name == "scene-3"], clips[clips.scene_name != "scene-3"]
    model = _create_tfsf(tiny_train_config().model, seed=3).eval()
    for k in (1, 3):
        got = RetrievalProbe(queries, db, root, (32, 32), k=k)(model)
        q_emb = embed_clips_with(model, queries, root, batch_size=2)
        db_emb = embed_clips_with(model, db, root, batch_size=5)
        ref = knn_future_ade(q_emb, futures(queries.fut_x, queries.fut_y), db_emb, futures(db.fut_x, db.fut_y), k)
        assert got["val_retrieval_ade"] == pytest.approx(ref, abs=1e-6)
    assert got["val_eff_rank"] == pytest.approx(effective_rank(q_emb.astype(np.float64)), rel=1e-4)
    with pytest.raises(StageInputError, match="fut_x"):
        RetrievalProbe(queries.drop(columns=["fut_x"]), db, root, (32, 32))

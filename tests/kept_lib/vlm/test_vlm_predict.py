import json
import logging
import shutil

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from _vlm_helpers import make_clip_rows, make_dataset_view, make_retrieve, view
from kept_lib.engine.stage_api import StageContext, StageInputError
from kept_lib.vlm.config import PredictConfig, VLMConfig
from kept_lib.dataset.constants import FUTURE_TIMES_S
from kept_lib.evaluation.baselines import constant_velocity_last_displacement
from kept_lib.vlm.predict import last_displacement_fallback
from kept_lib.vlm.prediction_table import predictions_schema
from kept_lib.vlm.stage import run_predict_stage


@pytest.fixture(scope="module")
def parents(tmp_path_factory, tiny_model_dir):
    root = tmp_path_factory.mktemp("artifacts")
    ds, dataroot = make_dataset_view(root)
    clips = view(root, "clips")
    test = make_clip_rows(dataroot, 6, "test", seed=1)
    kb = make_clip_rows(dataroot, 4, "kb", seed=2)
    test.to_parquet(clips.path / "test.parquet")
    kb.to_parquet(clips.path / "kb.parquet")
    ret = view(root, "retrieve")
    make_retrieve(test, kb, k=3, seed=0).to_parquet(ret.path / "test.parquet")
    stage_c = view(root, "stage_c")  # until fine-tuning exists: the backbone's model/ stands in
    shutil.copytree(tiny_model_dir, stage_c.path / "model")
    return {"dataset": ds, "clips": clips, "retrieve": ret, "stage_c": stage_c}


def _run(tmp_path, parents, **kw):
    cfg, vlm = PredictConfig(**kw), VLMConfig()
    out = tmp_path / "out"
    out.mkdir(parents=True)
    ctx = StageContext(stage="predict", config=cfg, parents=parents, out_dir=out, sections={"vlm": vlm, "predict": cfg},
                       log=logging.getLogger("test"), show_progress=False)
    summary = run_predict_stage(ctx, model=parents["stage_c"])
    json.dumps(summary)
    table = pq.read_table(out / "predictions.parquet")
    assert table.schema.equals(predictions_schema())
    return summary, table.to_pandas()


@pytest.mark.slow
def test_predict_constrained_every_clip_parses(tmp_path, parents):
    summary, df = _run(tmp_path, parents, top_k=2, batch_size=4)
    assert len(df) == 6 and df["clip_id"].tolist() == pd.read_parquet(parents["clips"].file("test.parquet"))["clip_id"].tolist()
    assert df["parsed"].all() and df["failure_reason"].isna().all() and not df["fallback_used"].any()
    assert summary["parse_rate"] == 1.0 and summary["failures_by_reason"] == {} and summary["fallbacks"] == 0
    assert all(len(v) == 6 for v in df["pred_x"]) and all(len(e) == 2 for e in df["exemplar_ids"])
    assert (df["prompt_tokens"] > 21 * 4).all() and (df["generated_tokens"] > 10).all()
    assert "latency_s" not in df.columns and summary["latency_s_mean"] > 0  # timings: the summary, not content
    assert summary["samples_per_s"] > 0 and summary["generated_tokens_per_s"] > 0
    assert summary["pixel_cache"]["hits"] > 0  # exemplar frames were reused across queries


@pytest.mark.slow
def test_predict_number_choice_reaches_the_decoder(tmp_path, parents):
    """predict.number_choice=median changes the numbers (random weights spread their mass), never the parse."""
    token, df_token = _run(tmp_path / "token", parents, top_k=1, batch_size=3)
    median, df_median = _run(tmp_path / "median", parents, top_k=1, batch_size=3, number_choice="median")
    assert (token["number_choice"], median["number_choice"]) == ("token", "median")
    assert df_median["parsed"].all() and median["parse_rate"] == 1.0
    assert (df_token["raw_text"] != df_median["raw_text"]).any()


def test_predict_unconstrained_counts_failures_and_falls_back(tmp_path, parents):
    summary, df = _run(tmp_path, parents, top_k=1, batch_size=3, constrained=False, max_new_tokens=16,
                       on_failure="constant_velocity_last_displacement")
    assert summary["n_clips"] == 6 and summary["failures"] == (~df["parsed"]).sum()
    assert summary["fallbacks"] == summary["failures"] == sum(summary["failures_by_reason"].values())
    assert summary["failures"] > 0  # random weights without constraints: no valid JSON
    failed = df[~df["parsed"]]
    assert failed["fallback_used"].all() and failed["pred_x"].map(len).eq(6).all()
    assert failed["failure_reason"].notna().all()


def test_predict_failures_left_as_failures(tmp_path, parents):
    summary, df = _run(tmp_path, parents, top_k=0, constrained=False, max_new_tokens=16, on_failure="fail", limit=3)
    assert len(df) == 3 and summary["left_as_failure"] == summary["failures"] > 0
    assert df.loc[~df["parsed"], "pred_x"].isna().all() and not df["fallback_used"].any()
    assert all(len(e) == 0 for e in df["exemplar_ids"])


def test_predict_bad_inputs_name_the_problem(tmp_path, parents):
    with pytest.raises(StageInputError, match="top_k = 4"):  # retrieve holds 3 neighbours per query
        _run(tmp_path / "a", parents, top_k=4)
    missing = dict(parents)
    del missing["retrieve"]
    with pytest.raises(StageInputError, match="retrieve"):
        _run(tmp_path / "b", missing, top_k=1)


def test_fallback_is_the_last_displacement_baseline():
    t = np.arange(-6, 1) * 0.5
    x, y, s = last_displacement_fallback(5.0 * t, 1.0 * t)
    np.testing.assert_allclose(x, 5.0 * np.asarray(FUTURE_TIMES_S))
    np.testing.assert_allclose(y, 1.0 * np.asarray(FUTURE_TIMES_S))
    np.testing.assert_allclose(s, np.hypot(5, 1))
    hx, hy = np.cumsum(np.linspace(1, 2, 7)) - 10.5, np.linspace(-1, 0, 7) ** 2
    np.testing.assert_array_equal(np.stack(last_displacement_fallback(hx, hy)[:2], -1),
                                  constant_velocity_last_displacement(hx, hy))
    x, y, s = last_displacement_fallback(np.zeros(7), np.zeros(7))  # standing history: stays (reads no speed)
    np.testing.assert_array_equal(x, 0.0)


@pytest.mark.slow
def test_caches_do_not_change_predictions(tmp_path, parents):
    s_fast, fast = _run(tmp_path / "fast", parents, top_k=2, batch_size=6, limit=4)
    s_naive, naive = _run(tmp_path / "naive", parents, top_k=2, batch_size=1, limit=4, cache_exemplar_pixels=False, kv_cache="dynamic")
    assert fast["raw_text"].tolist() == naive["raw_text"].tolist()
    assert s_fast["vision_feature_cache"]["hits"] > 0 and s_naive["vision_feature_cache"] is None


def test_predict_and_stage_c_choose_the_same_exemplars(tmp_path, parents):
    """One rule on both paths: same exemplars per clip, a partial-future neighbour skipped, a leak refused."""
    from kept_lib.finetune.samples import build_stage_c_samples

    clips = parents["clips"]
    test = pd.read_parquet(clips.path / "test.parquet")
    kb = pd.read_parquet(clips.path / "kb.parquet")
    kb.at[0, "fut_x"] = list(kb.fut_x[0][:5]) + [float("nan")]  # a partial future: never an exemplar
    ids = kb.clip_id.tolist()
    retrieval = pd.DataFrame({"clip_id": test.clip_id, "neighbor_ids": [[ids[(i + j) % 4] for j in range(4)] for i in range(6)]})
    root = tmp_path / "store"
    mine = {**parents, "clips": view(root, "clips"), "retrieve": view(root, "retrieve")}
    test.to_parquet(mine["clips"].path / "test.parquet")
    kb.to_parquet(mine["clips"].path / "kb.parquet")
    retrieval.to_parquet(mine["retrieve"].path / "test.parquet")
    summary, df = _run(tmp_path / "p", mine, top_k=2, batch_size=6, constrained=False, max_new_tokens=16)
    from_predict = dict(zip(df.clip_id, (list(e) for e in df.exemplar_ids)))
    samples = build_stage_c_samples(test, retrieval, kb, top_k=2, include_ego_status=True)
    from_stage_c = {s["clip_id"]: s["exemplar_ids"] for s in samples}
    assert from_predict == from_stage_c and len(from_predict) == 6
    assert summary["exemplars_skipped_invalid_future"] > 0 and all(ids[0] not in e for e in from_predict.values())
    assert from_predict[test.clip_id[1]] == [ids[1], ids[2]]  # retrieval order kept
    leak = kb.copy()
    leak.at[1, "scene_name"] = test.scene_name[1]  # query 1's best neighbour is now from its own scene
    leak.to_parquet(mine["clips"].path / "kb.parquet")
    with pytest.raises(StageInputError, match="own scene"):
        _run(tmp_path / "q", mine, top_k=2)
    with pytest.raises(StageInputError, match="own scene"):
        build_stage_c_samples(test, retrieval, leak, top_k=2, include_ego_status=True)

"""`kept runs`, `kept diff` and what `kept show` says about the run that made an artifact (issue 37 point 1)."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from _inprocess import ASSETS, NO_DELAY, TOY, build_toy_store, isolate_env, kept_main

from kept_lib.engine.lineage import RunRecord
from kept_lib.engine.artifact_keys import artifact_key
from kept_lib.engine.store import ArtifactStore


@pytest.fixture
def toy(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ASSETS))
    store = tmp_path / "store"
    isolate_env(monkeypatch, store, tmp_path / "prefect-home")
    monkeypatch.chdir(tmp_path)
    return store


def test_runs_lists_the_history_newest_first_with_overrides_and_what_each_did(toy, capfd):
    build_toy_store(toy)
    assert kept_main(capfd, "run", "--pipeline", TOY, *NO_DELAY)[0] == 0  # fully cached: recorded without Prefect
    build_toy_store(toy, (*NO_DELAY, "source.n=3"))
    assert kept_main(capfd, "run", "--pipeline", TOY, *NO_DELAY, "source.n=3", "--store", str(toy))[0] == 0
    rc, out, _ = kept_main(capfd, "runs")
    assert rc == 0
    rows = out.splitlines()[1:3]
    assert "source.n=3" in rows[0] and "source.n=3" not in rows[1]  # newest first
    assert all("kept-pipeline: 3 reused" in row for row in rows)
    assert "store.root" not in out  # --store is where the store is, not an override of a result
    history = json.loads(kept_main(capfd, "runs", "--json")[1])
    assert history["n_runs"] == 2
    newest, oldest = history["runs"]
    assert newest["overrides"] == [*NO_DELAY, "source.n=3"] and oldest["overrides"] == list(NO_DELAY)
    assert newest["config_digest"] != oldest["config_digest"] and newest["started"] >= oldest["started"]
    assert json.loads(kept_main(capfd, "runs", "--json", "--limit", "1")[1])["runs"] == [newest]


def test_runs_of_a_store_without_records_says_so(toy, capfd):
    rc, out, _ = kept_main(capfd, "runs")
    assert rc == 0 and "no run recorded" in out


def _evaluate(store: ArtifactStore, top_k: int, kept_l2: float, n: int = 6) -> str:
    """An evaluate artifact whose predict parent was made with ``top_k`` (table.parquet as evaluate writes it)."""
    predict_cfg = {"predict": {"top_k": top_k, "limit": 6}}
    pkey = artifact_key("predict", "p1", predict_cfg, {})
    store.compute("predict", pkey, lambda out, ck: (out / "p.json").write_text("{}") and {},
                  {"parents": {}, "config": predict_cfg, "code_version": "p1", "code_modules": [], "entry": "m:f"})
    cfg = {"evaluate": {"subset": "test"}}
    key = artifact_key("evaluate", "e1", cfg, {"predict": pkey})

    def build(out, ck):
        rows = [{"protocol": proto, "method": method, "n_samples": n, "L2_1s": l2 / 2, "L2_2s": l2, "L2_3s": 1.5 * l2,
                 "L2_avg": l2, "Col_avg": 0.5} for proto in ("uniad_noavg", "stp3_temavg")
                for method, l2 in (("KEPT", kept_l2), ("stay_still", 9.0))]
        pd.DataFrame(rows).to_parquet(out / "table.parquet")
        (out / "table.md").write_text("| table |\n")
        return {}

    store.compute("evaluate", key, build, {"parents": {"predict": pkey}, "config": cfg, "code_version": "e1",
                                          "code_modules": [], "entry": "m:f"})
    return key


def test_diff_shows_both_tables_their_differences_and_the_config_diff(toy, capfd):
    store = ArtifactStore(toy)
    a, b = _evaluate(store, 2, 5.0), _evaluate(store, 1, 4.2)
    record = RunRecord(store=store, command="kept-pipeline", config_digest="d" * 12, overrides=["predict.top_k=1"])
    record.add("evaluate", b, "computed", 1.0)
    record.finish()
    rc, out, err = kept_main(capfd, "diff", f"evaluate/{a[:8]}", record.run_id)  # an address and a run id
    assert rc == 0, err
    assert f"A: evaluate/{a}" in out and f"B: evaluate/{b}" in out
    assert f"made by    run {record.run_id}, config digest dddddddddddd" in out and "overrides predict.top_k=1" in out
    kept_rows = [line for line in out.splitlines() if line.startswith("KEPT ")]
    assert len(kept_rows) == 2  # one per protocol
    assert "5.00 -> 4.20 (-0.80)" in kept_rows[0] and "2.50 -> 2.10 (-0.40)" in kept_rows[0]
    assert "0.50 (=)" in kept_rows[0]
    assert [line for line in out.splitlines() if line.startswith("stay_still")][0].count("(=)") == 5
    assert "predict.top_k: 2 -> 1" in out and "1 field(s) differ" in out
    assert "predict.limit" not in out.split("config diff")[1]  # equal fields are not listed


def test_diff_refuses_what_is_not_an_evaluate_result_in_one_line(toy, capfd):
    store = ArtifactStore(toy)
    a = _evaluate(store, 2, 5.0)
    predict_key = store.read_manifest("evaluate", a)["parents"]["predict"]
    rc, out, err = kept_main(capfd, "diff", a[:8], f"predict/{predict_key[:8]}")
    assert rc == 2 and err.startswith("kept: ") and "is not an evaluate artifact" in err and len(err.splitlines()) == 1


def test_show_names_the_run_that_made_the_artifact(toy, capfd):
    store = ArtifactStore(toy)
    key = _evaluate(store, 2, 5.0)
    record = RunRecord(store=store, command="kept-pipeline", config_digest="e" * 12, config_files=["/x/smoke.yaml"],
                       overrides=["predict.top_k=2"])
    record.add("evaluate", key, "computed", 1.0)
    record.finish()
    later = RunRecord(store=store, command="kept-pipeline", config_digest="f" * 12, overrides=["kb.seed=9"])
    later.add("evaluate", key, "reused", 0.0)  # a later run that only reused it did not make it
    later.finish()
    rc, out, err = kept_main(capfd, "show", f"evaluate/{key[:10]}")
    assert rc == 0, err
    assert f"made by    run {record.run_id}, config digest eeeeeeeeeeee (smoke.yaml; overrides predict.top_k=2)" in out
    assert "code       e1" in out and "date       " in out and f"{record.machine['host']}" in out
    assert "kb.seed=9" not in out


def test_diff_of_a_damaged_result_is_one_line_not_its_numbers(toy, capfd):
    store = ArtifactStore(toy)
    a, b = _evaluate(store, 2, 5.0), _evaluate(store, 1, 4.2)
    (toy / "evaluate" / b / "table.parquet").write_bytes(b"not parquet at all")  # edited after it was made
    rc, out, err = kept_main(capfd, "diff", a[:8], b[:8])
    assert rc == 2 and err.startswith("kept: ") and f"evaluate/{b[:12]} is not whole" in err and "Traceback" not in err

"""Telling runs apart (issue 37 point 1): run records keep their config files, overrides and machine; the
run that made an artifact is found; two results' configs are compared field by field."""

from __future__ import annotations

import itertools
import random

from kept_lib.engine.lineage import RunRecord
from kept_lib.engine.run_history import (config_differences, flatten_config, making_run, provenance_facts,
                                         provenance_lines, run_did, runs_newest_first)
from kept_lib.engine.artifact_keys import artifact_key
from kept_lib.engine.store import ArtifactStore


def _artifact(store: ArtifactStore, stage: str, config: dict, parents: dict[str, str] | None = None) -> str:
    parents = parents or {}
    key = artifact_key(stage, "v1", config, parents)
    fields = {"parents": parents, "config": config, "code_version": "v1", "code_modules": [], "entry": "m:f"}
    store.compute(stage, key, lambda out, ckpt: (out / "x.json").write_text("1") and {}, fields)
    return key


def _run(store: ArtifactStore, run_id: str, started: str, entries: list[tuple[str, str, str]], overrides: list[str]):
    record = RunRecord(store=store, run_id=run_id, started=started, command="kept-pipeline", config_digest=run_id[-4:] * 3,
                       config_files=["/repo/configs/default.yaml"], overrides=overrides)
    for stage, key, status in entries:
        record.add(stage, key, status, 0.1)
    record.finish()
    return record


def test_a_run_record_keeps_what_its_config_was_made_of_and_where_it_ran(tmp_path):
    store = ArtifactStore(tmp_path)
    record = _run(store, "20260101T000000-aaaaaa", "2026-01-01T00:00:00", [],
                  ["predict.top_k=1", f"store.root={tmp_path}", "run.show_progress=false"])
    saved = runs_newest_first(store)[0]
    assert saved["overrides"] == ["predict.top_k=1"]  # store.* / run.* change no result, as in the digest
    assert saved["config_files"] == ["/repo/configs/default.yaml"]
    assert saved["machine"]["cpu_count"] and saved["machine"]["host"] and "OMP_NUM_THREADS" in saved["machine"]["numeric_env"]
    assert saved["run_id"] == record.run_id


def test_the_run_that_made_an_artifact_is_the_newest_that_computed_it_not_one_that_reused_it(tmp_path):
    store = ArtifactStore(tmp_path)
    key = _artifact(store, "predict", {"predict": {"top_k": 1}})
    _run(store, "20260101T000000-aaaaaa", "2026-01-01T00:00:00", [("predict", key, "computed")], ["predict.top_k=1"])
    _run(store, "20260102T000000-bbbbbb", "2026-01-02T00:00:00", [("predict", key, "reused")], ["predict.top_k=1", "kb.seed=3"])
    _run(store, "20260103T000000-cccccc", "2026-01-03T00:00:00", [("predict", "other", "computed")], [])
    assert [r["run_id"][-6:] for r in runs_newest_first(store)] == ["cccccc", "bbbbbb", "aaaaaa"]
    assert making_run(store, "predict", key)["run_id"].endswith("aaaaaa")
    lines = provenance_lines(provenance_facts(store, "predict", key))
    assert lines[0] == "made by    run 20260101T000000-aaaaaa, config digest aaaaaaaaaaaa (default.yaml; overrides predict.top_k=1)"
    assert [line.split()[0] for line in lines] == ["made", "date", "code", "machine"] and "v1" in lines[2]
    assert run_did(runs_newest_first(store)[1]) == "kept-pipeline: 1 reused"


def test_an_artifact_no_run_computed_says_so(tmp_path):
    store = ArtifactStore(tmp_path)
    key = _artifact(store, "kb", {"kb": {"n_clusters": 2}})
    assert "no run record" in provenance_lines(provenance_facts(store, "kb", key))[0]


def test_config_differences_match_a_brute_force_comparison_of_random_configs():
    rng = random.Random(0)
    sections, fields = ["predict", "kb", "encoder"], "uvwxyz"

    def random_config():  # sections with at least one field each
        return {s: {f: rng.choice([0, 1, "a", [1, 2], None]) for f in rng.sample(fields, rng.randint(1, 4))}
                for s in rng.sample(sections, rng.randint(0, 3))}

    for _ in range(300):
        a, b = random_config(), random_config()
        expected = {}
        for section, field in itertools.product(sections, fields):
            va, vb = (c[section][field] if field in c.get(section, {}) else "(absent)" for c in (a, b))
            if va != vb:
                expected[f"{section}.{field}"] = (va, vb)
        got = config_differences(a, b)
        assert {f: (va, vb) for f, va, vb in got} == expected
        assert [f for f, _, _ in got] == sorted(expected)


def test_flatten_config_keeps_lists_as_values():
    assert flatten_config({"a": {"b": [1, 2], "c": {"d": None}}}) == {"a.b": [1, 2], "a.c.d": None}


def test_the_numeric_mode_tells_runs_apart_where_other_run_settings_do_not():
    from kept_lib.engine.lineage import config_digest, result_overrides
    from kept_lib.pipeline import KEPT

    native = KEPT.load_config().model_dump(mode="json")
    quiet = KEPT.load_config([], ["run.show_progress=false"]).model_dump(mode="json")
    reproducible = KEPT.load_config([], ["run.numerics=reproducible"]).model_dump(mode="json")
    assert config_digest(quiet) == config_digest(native) != config_digest(reproducible)
    assert result_overrides(["run.show_progress=false", "store.root=/x", "run.numerics=reproducible", "kb.seed=1"]) == [
        "run.numerics=reproducible", "kb.seed=1"]

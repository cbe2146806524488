"""The one executor (kept_lib/engine/execute.py, issue 38 point 2): its walk, force and reuse decisions, run record
and console lines, with the local backend on the toy graph (tests/assets/toy_kept), no Prefect."""

from __future__ import annotations

import json
import re
import sys
from contextlib import nullcontext

import pytest

from kept_lib.engine.dag import load_definition, plan
from kept_lib.engine.execute import LocalBackend, Outcome, execute, new_record, stage_lines_off, stored_plan, unknown_force
from kept_lib.engine.lineage import RUNS_DIR
from kept_lib.engine.store import ArtifactStore

TOY = "toy_kept.graph:TOY"
NO_DELAY = ["source.delay_s=0", "double.delay_s=0", "total.delay_s=0"]
LINE = re.compile(r"^  (\S+)\s+([0-9a-f]{12})  (\S+)\s+[\d.]+ s$", re.M)  # the executor's stage_line


def _toy(tmp_path, *overrides: str):
    definition = load_definition(TOY)
    cfg = definition.load_config([], [*NO_DELAY, f"store.root={tmp_path / 'store'}", *overrides])
    return definition, cfg, plan(definition.graph, cfg), ArtifactStore.for_config(cfg)


def _run(tmp_path, *overrides: str, force=(), backend=None, record=True):
    definition, cfg, the_plan, store = _toy(tmp_path, *overrides)
    rec = new_record(store, cfg, "test", [], list(overrides)) if record else None
    return execute(the_plan, store, backend or LocalBackend(store, cfg, show_progress=False), record=rec, force=force), store


def _latest(store: ArtifactStore) -> dict:
    return json.loads((store.root / RUNS_DIR / "latest.json").read_text())


def _statuses(result: dict) -> dict[str, str]:
    return {name: ref["status"] for name, ref in result["stages"].items()}


def test_a_run_computes_in_dag_order_then_reuses_and_records_both(tmp_path, capfd):
    first, store = _run(tmp_path)
    assert _statuses(first) == {"source": "computed", "double": "computed", "total": "computed"}  # flaky: off
    record = _latest(store)
    assert record["run_id"] == first["run_id"] and record["status"] == "completed" and record["finished"]
    assert [(s["stage"], s["status"]) for s in record["stages"]] == [(n, "computed") for n in ("source", "double", "total")]
    assert all(s["files_digest"] for s in record["stages"])  # what the run saw
    assert (store.root / RUNS_DIR / f"{first['run_id']}.json").is_file()
    err = capfd.readouterr().err
    assert {m[1]: m[3] for m in LINE.finditer(err)} == _statuses(first)  # one console line per stage

    again, _ = _run(tmp_path)
    assert _statuses(again) == {"source": "reused", "double": "reused", "total": "reused"}
    assert {n: r["key"] for n, r in again["stages"].items()} == {n: r["key"] for n, r in first["stages"].items()}
    assert [s["status"] for s in _latest(store)["stages"]] == ["reused"] * 3


def test_force_rebuilds_the_named_stage_only(tmp_path):
    _run(tmp_path)
    result, _ = _run(tmp_path, force={"double"})
    assert _statuses(result) == {"source": "reused", "double": "forced", "total": "reused"}
    assert unknown_force(["source", "double"], {"double"}) == ""
    assert unknown_force(["source", "double"], {"dobule", "x"}) == ("--force names unknown stage(s) dobule, x; "
                                                                   "stages: source, double")


def test_stages_the_plan_leaves_out_are_skipped(tmp_path):
    definition, cfg, _, store = _toy(tmp_path)
    until_double = plan(definition.graph, cfg, until="double")
    result = execute(until_double, store, LocalBackend(store, cfg, show_progress=False), record=None)
    assert list(result["stages"]) == ["source", "double"] and result["run_id"] is None
    assert not (store.root / RUNS_DIR).exists()  # no record asked for, none written
    result, _ = _run(tmp_path, "flaky.enabled=true")  # switched on: now planned, after the others
    assert list(result["stages"]) == ["source", "double", "total", "flaky"]


def test_stored_plan_says_whether_anything_needs_computing(tmp_path):
    _, _, the_plan, store = _toy(tmp_path)
    assert stored_plan(the_plan, store) is None  # an empty store
    _run(tmp_path)
    checked = stored_plan(the_plan, store)
    assert list(checked) == the_plan.names and all(s >= 0 for s in checked.values())
    assert stored_plan(the_plan, store, force={"total"}) is None
    (store.path_for("double", the_plan.get("double").key) / "values.json").write_text("[]")  # damaged
    assert stored_plan(the_plan, store) is None


def test_a_stored_run_reuses_without_running_the_store_and_writes_the_record_once(tmp_path, monkeypatch):
    _, cfg, the_plan, store = _toy(tmp_path)
    _run(tmp_path)
    checked = stored_plan(the_plan, store)
    monkeypatch.setattr("kept_lib.engine.execute.run_planned_stage", lambda *a, **k: pytest.fail("ran a stage"))
    saves = []
    record = new_record(store, cfg, "kept-pipeline")
    monkeypatch.setattr(type(record), "save", lambda self: saves.append(self.status))
    result = execute(the_plan, store, LocalBackend(store, cfg, stored=checked), record=record, save_each_stage=False)
    assert _statuses(result) == {n: "reused" for n in the_plan.names}
    assert [s["seconds"] for s in record.stages] == [round(checked[n], 3) for n in the_plan.names]  # the checks' time
    assert saves == ["completed"]


class _Recording:
    """A backend that records what the engine asks of it, and fails on ``fail_at``."""

    def __init__(self, fail_at: str | None = None) -> None:
        self.log, self.calls, self.events, self.fail_at = None, [], [], fail_at

    def session(self, record):
        self.events.append(("session", record.status if record else None))
        return nullcontext()

    def run_stage(self, stage, force, parents):
        self.calls.append((stage.name, force, [(p.stage, p.key) for p in parents]))
        if stage.name == self.fail_at:
            raise RuntimeError(f"{stage.name} broke")
        return Outcome("computed", seconds=1.25)

    def finished(self, record):
        self.events.append(("finished", record.status if record else None))


def test_the_backend_gets_each_stage_with_its_force_flag_and_its_parents_refs(tmp_path):
    _, _, the_plan, _ = _toy(tmp_path)
    backend = _Recording()
    result, store = _run(tmp_path, force={"total"}, backend=backend)
    keys = {s.name: s.key for s in the_plan.stages}
    assert backend.calls == [("source", False, []), ("double", False, [("source", keys["source"])]),
                             ("total", True, [("double", keys["double"])])]
    assert backend.events == [("session", "running"), ("finished", "completed")]
    assert [s["seconds"] for s in _latest(store)["stages"]] == [1.25] * 3  # the backend's own measure


def test_a_failing_stage_marks_the_record_failed_and_keeps_what_finished(tmp_path, capfd):
    backend = _Recording(fail_at="double")
    with pytest.raises(RuntimeError, match="double broke"):
        _run(tmp_path, backend=backend)
    record = _latest(ArtifactStore(tmp_path / "store"))
    assert record["status"] == "failed" and [s["stage"] for s in record["stages"]] == ["source"]
    assert backend.events[-1] == ("finished", "failed")
    with pytest.raises(RuntimeError, match="failed half-way"):  # a real stage of the local backend
        _run(tmp_path, "flaky.enabled=true", "flaky.fail_midway=true")
    assert _latest(ArtifactStore(tmp_path / "store"))["status"] == "failed"


def test_the_record_is_on_disk_while_the_run_is_going(tmp_path):
    """Written at the start and after every stage, so a killed run leaves what finished."""
    seen = []

    class Peeking(_Recording):
        def run_stage(self, stage, force, parents):
            seen.append([s["stage"] for s in _latest(ArtifactStore(tmp_path / "store"))["stages"]])
            return super().run_stage(stage, force, parents)

    _run(tmp_path, backend=Peeking())
    assert seen == [[], ["source"], ["source", "double"]]


def test_stage_lines_off_silences_the_console_only(tmp_path, capfd):
    with stage_lines_off():
        result, store = _run(tmp_path)
    assert not LINE.search(capfd.readouterr().err)
    assert len(_latest(store)["stages"]) == len(result["stages"]) == 3


def test_the_executor_is_in_no_stage_code_version_and_imports_no_prefect():
    """Editing the executor moves no key; the local backend runs without Prefect."""
    import subprocess

    from kept_lib import KEPT_PIPELINE
    from kept_lib.engine.codeversion import code_version

    for spec in load_definition(KEPT_PIPELINE).graph.stages:
        assert "kept_lib.engine.execute" not in code_version(spec.entry)[1], spec.name
    code = "import sys, kept_lib.engine.execute; sys.exit('prefect' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0

"""The real KEPT pipeline, every stage, on the smallest synthetic world (tests/assets/smoke.yaml), on CPU.

One run per test session (``full_store`` in tests/flows/conftest.py) computes everything; the other tests
copy that store and change one config value so that only the stage under test (and what it needs)
recomputes. Fault tests kill `kept run` with SIGKILL in the middle of a stage and check that the rerun
completes, reuses every finished artifact and leaves nothing damaged.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _inprocess import isolate_env, kept_main, stage_lines
from kept_lib.engine.parallel import local_process_count
from _smoke import REPO, SHARED_SERVER, SMOKE, STAGES, _env, assert_store_whole, kept, last_run, statuses  # noqa: F401 (test_dask imports some)

pytestmark = [pytest.mark.slow, pytest.mark.prefect]


def test_every_stage_runs_and_a_rerun_reuses_everything(full_store, prefect_home, monkeypatch, capfd):
    assert statuses(full_store) == {s: "computed" for s in STAGES}
    first = last_run(full_store)
    ev = full_store / "evaluate" / first["evaluate"]["key"]
    table = (ev / "table.md").read_text()
    assert "KEPT" in table and "constant_velocity" in table
    assert (ev / "report.html").stat().st_size > 10_000
    summary = json.loads((ev / "manifest.json").read_text())["summary"]
    assert summary  # real measured numbers, not an empty dict
    # the input protocol is named from the predict artifact's real config, and the rows carry the marks
    assert summary["kept_input_protocol"] == "paper_ego" and "KEPT input protocol: `paper_ego`" in table
    assert "| KEPT*† |" in table and "| constant_velocity_last_displacement | no_command |" in table
    # the run hands the stages run.local_processes (default: the machine's cores, at most 4): the world's
    # scenes were written by that many processes
    dataset = json.loads((full_store / "dataset" / first["dataset"]["key"] / "manifest.json").read_text())["summary"]
    assert dataset["generation_processes"] == local_process_count(None)
    isolate_env(monkeypatch, full_store, prefect_home)
    rc, out, err = kept_main(capfd, "run", "--config", str(SMOKE))  # in-process: nothing is killed here
    assert rc == 0, err
    assert statuses(full_store) == {s: "reused" for s in STAGES}
    # Quiet by default (issue 21, point 3): one line per stage, the run, the headline, then the report.
    lines = (err + out).splitlines()
    assert len(lines) <= 20, lines
    assert stage_lines(err) == {s: "reused" for s in STAGES}
    assert "kept_uniad_noavg_L2_avg" in err
    assert out.splitlines()[-1] == str(ev / "report.html")
    second = last_run(full_store)
    assert sum(r["seconds"] for r in second.values()) * 10 <= sum(r["seconds"] for r in first.values())
    tree = kept_main(capfd, "lineage", "evaluate", "--config", str(SMOKE))[1]
    for stage in STAGES:
        assert stage in tree
    assert_store_whole(full_store)


def test_rerun_one_stage_on_cached_parents(store_copy, prefect_home):
    kept(store_copy, prefect_home, "run", "--stage", "clips", "--force", "clips")
    assert statuses(store_copy) == {"dataset": "reused", "split": "reused", "clips": "forced"}
    kept(store_copy, prefect_home, "run", "--stage", "retrieve", "retrieve.top_k=1", "--upstream", "reuse")
    assert statuses(store_copy)["retrieve"] == "computed"
    assert {s for s, v in statuses(store_copy).items() if v == "computed"} == {"retrieve"}


def _run_and_kill(store: Path, prefect_home: Path, args: list[str], ready, timeout: float = 300) -> None:
    """Start `kept run ARGS`, wait until ``ready()`` is true, then SIGKILL its whole process group."""
    cmd = [sys.executable, "-m", "flows.cli", "run", "--config", str(SMOKE), *args]
    proc = subprocess.Popen(cmd, env=_env(store, prefect_home), cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + timeout
    try:
        while not ready():
            if proc.poll() is not None:
                raise AssertionError(f"kept run {args} ended (rc {proc.returncode}) before the kill point")
            if time.monotonic() > deadline:
                raise AssertionError(f"kill point of {args} not reached in {timeout} s")
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=60)


def _writing(store: Path, stage: str):
    return lambda: any((store / stage / ".tmp").glob("*")) if (store / stage / ".tmp").is_dir() else False


@pytest.mark.parametrize(
    ("stage", "override"),
    [("clips", "clips.finetune_sft_stride=5"), ("kb", "kb.seed=7")],
)
def test_kill_during_a_stage_then_rerun_completes(store_copy, prefect_home, stage, override):
    _run_and_kill(store_copy, prefect_home, ["--until", stage, override], _writing(store_copy, stage))
    kept(store_copy, prefect_home, "run", "--until", stage, override)
    st = statuses(store_copy)
    assert st.pop(stage) == "computed"
    assert set(st.values()) == {"reused"}  # every finished upstream artifact is reused
    assert_store_whole(store_copy)
    assert not list((store_copy / stage / ".tmp").glob("*"))  # the killed run's half-written folder is gone


def _has_checkpoint(root: Path, folder_prefix: str):
    """A committed checkpoint: ``<prefix><n>/state.json`` (temp folders are renamed into place when whole)."""
    return lambda: root.is_dir() and any(p.parent.name.startswith(folder_prefix) for p in root.rglob("state.json"))


def test_kill_during_encoder_training_resumes_from_its_last_epoch(store_copy, prefect_home):
    overrides = ["encoder.seed=1", "encoder.epochs=2"]
    _run_and_kill(store_copy, prefect_home, ["--until", "encoder", *overrides],
                  _has_checkpoint(store_copy / "_checkpoints" / "encoder", "step_"))
    kept(store_copy, prefect_home, "run", "--until", "encoder", *overrides)
    st = statuses(store_copy)
    assert st.pop("encoder") == "computed" and set(st.values()) == {"reused"}
    key = last_run(store_copy)["encoder"]["key"]
    summary = json.loads((store_copy / "encoder" / key / "manifest.json").read_text())["summary"]
    assert summary["resumed_from_epoch"] >= 1, summary
    assert_store_whole(store_copy)


def test_kill_during_lora_training_resumes_from_checkpoint(store_copy, prefect_home):
    overrides = ["stage_a.seed=3", "stage_a.max_samples=40"]  # ~20 steps: time to kill after a checkpoint
    ckpts = store_copy / "_checkpoints" / "stage_a"
    _run_and_kill(store_copy, prefect_home, ["--until", "stage_a", *overrides], _has_checkpoint(ckpts, "step_"))
    kept(store_copy, prefect_home, "run", "--until", "stage_a", *overrides)
    assert statuses(store_copy)["stage_a"] == "computed"
    key = last_run(store_copy)["stage_a"]["key"]
    summary = json.loads((store_copy / "stage_a" / key / "manifest.json").read_text())["summary"]
    assert summary["resumed_from_step"] > 0, summary
    assert not (ckpts / key).exists()  # resumable state is dropped once the artifact is committed
    assert_store_whole(store_copy)


def test_two_runs_at_once_on_one_store(store_copy, prefect_home, tmp_path):
    before = {p.name for p in (store_copy / "_runs").glob("2*.json")}
    args = ["--until", "kb", "kb.seed=11", "encoder.seed=5"]
    cmd = [sys.executable, "-m", "flows.cli", "run", "--config", str(SMOKE), *args]
    procs = [
        subprocess.Popen(cmd, env=_env(store_copy, tmp_path / f"ph{i}"), cwd=REPO, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
        for i in range(2)
    ]
    outs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs[1][-3000:]
    runs = [json.loads(p.read_text()) for p in (store_copy / "_runs").glob("2*.json") if p.name not in before]
    assert [r["status"] for r in runs] == ["completed", "completed"]
    for stage in ("encoder", "kb"):  # computed once, by whichever run got the key's lock first
        assert sorted(s["status"] for r in runs for s in r["stages"] if s["stage"] == stage) == ["computed", "reused"]
    assert_store_whole(store_copy)


def test_top_k_ablation_reuses_everything_but_predict_and_evaluate(store_copy, prefect_home, monkeypatch, capfd):
    url = SHARED_SERVER.url()
    isolate_env(monkeypatch, store_copy, prefect_home, api_url=url)
    rc, out, err = kept_main(capfd, "ablate", "top_k", "--config", str(SMOKE), api_url=url)
    assert rc == 0, err
    assert "Top-K" in out
    # Quiet (issue 21, point 3): a line per variant, no Prefect state lines, no library warnings or bars.
    assert "Finished in state" not in err and "Warning" not in err and "Loading weights" not in err, err
    assert len(err.splitlines()) <= 8, err
    assert out.splitlines()[-1].endswith("table.md")
    runs = [json.loads(p.read_text()) for p in sorted((store_copy / "_runs").glob("2*.json"))]
    ablation_runs = [r for r in runs if r["command"] == "kept-pipeline"][-5:]
    for r in ablation_runs:
        recomputed = {s["stage"] for s in r["stages"] if s["status"] != "reused"}
        assert recomputed <= {"predict", "evaluate"}, recomputed
    from kept_lib.engine.store import ArtifactStore

    (ablation,) = [m for m in ArtifactStore(store_copy).iter_manifests() if m["stage"] == "ablation"]
    assert len(ablation["parents"]) == 5 and ablation["summary"]["variants"] == 5
    tree = kept_main(capfd, "lineage", "ablation")[1]
    assert tree.count("evaluate ") == 5

"""Stages sent to the pool that fits them (issue 35, point 6), on one host as a user scaling out would do it: a
Prefect server, a CPU and a GPU process work pool, `prefect deploy --all` from prefect.yaml, one worker per pool.

The toy pipeline's `double` is sent to the GPU pool (run.stage_deployments), the other stages to the CPU pool.
The deployer's KEPT_REPO names no checkout (the pull step is resolved on the workers); the CPU worker has
KEPT_REPO and KEPT_ARTIFACTS set, the GPU worker neither (its checkout is the installed package's, its store the
root the trigger sends). Then a run whose workers and processes are killed is marked Crashed by Prefect's
heartbeat automation (flows/dead_runs.py), Running and Cancelling alike. Fast checks: test_dispatch_checks.py.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from uuid import UUID

import pytest
from _inprocess import NO_DELAY, TOY, build_toy_store
from _smoke import REPO, SharedPrefectServer

pytestmark = [pytest.mark.slow, pytest.mark.prefect]

ASSETS = REPO / "tests" / "assets"
POOLS = {"cpu": "kept-process", "gpu": "kept-gpu"}  # prefect.yaml's definitions.work_pools
TO_POOLS = [*NO_DELAY, "run.stage_deployments={double: kept-stage/stage-gpu}"]  # source, total: CPU; double: GPU
HEARTBEAT_S = 30  # Prefect's minimum
WITHIN_S = 45  # the dead-run automation's window in this test (a real server: 90, three heartbeats)
RUN_TIMEOUT_S = 480  # one pipeline run: 4 flow-run processes, each importing Prefect and kept on a loaded 2-core box


class Cluster:
    """One server, two pools, the deployments, one worker per pool; the artifact store the CPU worker uses."""

    def __init__(self, home: Path) -> None:
        self.home = home
        self.store = home / "shared-store"
        self.server = SharedPrefectServer()
        self.workers: dict[str, subprocess.Popen] = {}
        self.url: str | None = None

    def env(self, **extra: str) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if k not in ("KEPT_ARTIFACTS", "KEPT_REPO", "PREFECT_API_URL")}
        env.update({"PREFECT_API_URL": self.url or "", "PREFECT_HOME": str(self.home / "prefect-home"),
                    "PYTHONPATH": os.pathsep.join([str(ASSETS), str(REPO)]), "DO_NOT_TRACK": "1",
                    "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "PYTHONUNBUFFERED": "1",
                    "PREFECT_FLOWS_HEARTBEAT_FREQUENCY": str(HEARTBEAT_S), "PREFECT_WORKER_QUERY_SECONDS": "2"})
        env.update(extra)
        return env

    def prefect(self, *args: str, **extra: str) -> subprocess.CompletedProcess:
        done = subprocess.run([sys.executable, "-m", "prefect", *args], env=self.env(**extra), cwd=REPO,
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, f"prefect {' '.join(args)}: {done.stdout[-2000:]}\n{done.stderr[-3000:]}"
        return done

    def start(self) -> None:
        self.url = self.server.url()
        assert self.url, "the test's Prefect server did not start"
        for pool in POOLS.values():
            self.prefect("work-pool", "create", pool, "--type", "process")
        # the deployer's KEPT_REPO is no checkout: a pull step that froze it would fail on every worker
        self.prefect("--no-prompt", "deploy", "--all", KEPT_REPO="/nonexistent/deployers-checkout")
        self.start_worker("cpu", KEPT_REPO=str(REPO), KEPT_ARTIFACTS=str(self.store))
        self.start_worker("gpu")  # no KEPT_REPO, no KEPT_ARTIFACTS

    def start_worker(self, kind: str, **extra: str) -> None:
        log = open(self.home / f"worker-{kind}.log", "ab")
        self.workers[kind] = subprocess.Popen(
            [sys.executable, "-m", "prefect", "worker", "start", "--pool", POOLS[kind], "--name", f"{kind}-worker"],
            env=self.env(**extra), cwd=self.home, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()

    def kill_workers(self) -> None:
        for proc in self.workers.values():
            _kill_group(proc.pid)
            proc.wait(timeout=30)
        self.workers.clear()

    def stop(self) -> None:
        for proc in self.workers.values():  # a worker stops its own flow runs on SIGTERM
            with _no_such_process():
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in self.workers.values():
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                _kill_group(proc.pid)
                proc.wait(timeout=30)
        self.workers.clear()
        self.server.stop()

    def worker_logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}" for p in self.home.glob("worker-*.log"))


class _no_such_process:
    def __enter__(self):
        return self

    def __exit__(self, kind, *_):
        return kind is ProcessLookupError


def _kill_group(pid: int) -> None:
    with _no_such_process():
        os.killpg(pid, signal.SIGKILL)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    c = Cluster(tmp_path_factory.mktemp("dispatch"))
    try:
        c.start()
        yield c
    finally:
        c.stop()


@pytest.fixture
def api(cluster):
    """This process's Prefect client settings pointed at the cluster's server."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings({PREFECT_API_URL: cluster.url}):
        yield


def _client():
    from prefect.client.orchestration import get_client

    return get_client(sync_client=True)


def _children(parent_id) -> list:
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterParentFlowRunId

    with _client() as client:
        return client.read_flow_runs(flow_run_filter=FlowRunFilter(
            parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=[parent_id])))


def _files(store: Path) -> dict[tuple[str, str], dict[str, str]]:
    """(stage, key) -> {file: sha256} of every artifact in the store."""
    from kept_lib.engine.store import ArtifactStore

    return {(m["stage"], m["key"]): {f: v["sha256"] for f, v in m["files"].items()}
            for m in ArtifactStore(store).iter_manifests()}


def _wait(what: str, probe, timeout_s: float, diagnose=lambda: ""):
    """Poll ``probe`` (no sleep-and-hope: every wait ends on a state it reads) until it returns something truthy."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if found := probe():
            return found
        time.sleep(1)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}\n{diagnose()}")


def test_a_pipeline_run_sends_each_stage_to_its_pool_and_ends_with_a_local_runs_artifacts(cluster, api, tmp_path):
    from prefect.deployments import run_deployment

    parent = run_deployment("kept-pipeline/pipeline", parameters={"pipeline": TOY, "overrides": TO_POOLS},
                            timeout=RUN_TIMEOUT_S, as_subflow=False)
    assert parent.state.is_completed(), f"{parent.state.name}: {parent.state.message}\n{cluster.worker_logs()}"
    assert parent.work_pool_name == POOLS["cpu"]  # the trigger computes nothing: it waits on the CPU pool
    runs = {run.parameters["stage"]: run for run in _children(parent.id)}
    assert {stage: run.work_pool_name for stage, run in runs.items()} == {
        "source": POOLS["cpu"], "double": POOLS["gpu"], "total": POOLS["cpu"]}
    assert all(run.state.is_completed() for run in runs.values())
    assert runs["double"].parameters["upstream"] == "reuse" and runs["double"].parameters["store_id"]

    local = tmp_path / "local-store"
    build_toy_store(local)  # what `kept run --pipeline toy_kept.graph:TOY` with the same overrides computes
    assert _files(cluster.store) == _files(local)
    record = json.loads((cluster.store / "_runs" / "latest.json").read_text())  # the trigger finished last
    assert record["command"] == "kept-pipeline" and record["flow_run_id"] == str(parent.id)
    assert [(s["stage"], s["status"]) for s in record["stages"]] == [
        ("source", "computed"), ("double", "computed"), ("total", "computed")]

    again = run_deployment("kept-pipeline/pipeline", parameters={"pipeline": TOY, "overrides": TO_POOLS},
                           timeout=RUN_TIMEOUT_S, as_subflow=False)
    assert again.state.is_completed(), again.state.message
    assert _children(again.id) == []  # every stage stored: nothing is sent, no worker starts a process
    assert _files(cluster.store) == _files(local)

    double = next((cluster.store / "double").glob("[0-9a-f]*"))
    (double / "values.json").unlink()  # damaged: only double is sent again, and its worker repairs it
    repair = run_deployment("kept-pipeline/pipeline", parameters={"pipeline": TOY, "overrides": TO_POOLS},
                            timeout=RUN_TIMEOUT_S, as_subflow=False)
    assert repair.state.is_completed(), repair.state.message
    assert [(run.parameters["stage"], run.work_pool_name) for run in _children(repair.id)] == [("double", POOLS["gpu"])]
    record = json.loads((cluster.store / "_runs" / "latest.json").read_text())
    assert [(s["stage"], s["status"]) for s in record["stages"]] == [  # "repaired": read from the worker's record
        ("source", "reused"), ("double", "repaired"), ("total", "reused")]
    assert _files(cluster.store) == _files(local)


def test_a_worker_refuses_a_store_that_is_not_the_triggers_a_plan_with_another_key_and_no_store(cluster, api):
    from prefect.deployments import run_deployment

    from kept_lib.engine.store_identity import read_store_id

    from flows.dispatch import DispatchError, deployment_pools

    assert deployment_pools({"kept-stage/stage", "kept-stage/stage-gpu"}) == {
        "kept-stage/stage": POOLS["cpu"], "kept-stage/stage-gpu": POOLS["gpu"]}
    with pytest.raises(DispatchError, match=rf"^deployment kept-stage/nope \(run.stage_deployments / "
                                            rf"run.default_deployment\) is not on the Prefect server at {cluster.url}"):
        deployment_pools({"kept-stage/stage", "kept-stage/nope"})
    store_id = read_store_id(cluster.store)
    assert store_id, "the first test's trigger wrote the store's id"
    sent = {"stage": "total", "pipeline": TOY, "overrides": list(NO_DELAY), "upstream": "reuse",
            "store": str(cluster.store)}
    foreign = run_deployment("kept-stage/stage", parameters={**sent, "store_id": "0" * 32}, timeout=RUN_TIMEOUT_S,
                             as_subflow=False)
    assert foreign.state.is_failed(), foreign.state
    assert f"holds store id {store_id[:12]}, not {'0' * 12}, the store this run was started on" in foreign.state.message
    other_key = run_deployment("kept-stage/stage-gpu", parameters={**sent, "store_id": store_id, "key": "f" * 64},
                               timeout=RUN_TIMEOUT_S, as_subflow=False)
    assert other_key.state.is_failed(), other_key.state
    assert "the run that sent it planned ffffffffffff" in other_key.state.message
    recorded = [json.loads(p.read_text()).get("flow_run_id") for p in (cluster.store / "_runs").glob("*.json")]
    assert str(foreign.id) not in recorded  # refused before it wrote a run record into the store
    unnamed = run_deployment("kept-stage/stage-gpu", parameters={"stage": "source", "pipeline": TOY},
                             timeout=RUN_TIMEOUT_S, as_subflow=False)  # the GPU worker has no KEPT_ARTIFACTS
    assert unnamed.state.is_failed(), unnamed.state
    assert "names no artifact store and KEPT_ARTIFACTS is not set on worker" in unnamed.state.message


def test_kept_run_with_dispatch_on_sends_its_stages_to_the_pools_too(cluster, api):
    """`kept run run.dispatch=deployments` on a machine that sees the store and the server: the same trigger."""
    from _inprocess import stage_lines

    overrides = [*TO_POOLS, "source.n=7", "run.dispatch=deployments"]  # new keys: every stage to compute
    done = subprocess.run([sys.executable, "-m", "flows.cli", "run", "--pipeline", TOY, *overrides],
                          env=cluster.env(KEPT_ARTIFACTS=str(cluster.store)), cwd=REPO, capture_output=True,
                          text=True, timeout=RUN_TIMEOUT_S)
    assert done.returncode == 0, f"{done.stdout[-2000:]}\n{done.stderr[-4000:]}\n{cluster.worker_logs()}"
    assert stage_lines(done.stderr) == {"source": "computed", "double": "computed", "total": "computed"}
    record = json.loads((cluster.store / "_runs" / "latest.json").read_text())
    runs = {run.parameters["stage"]: run.work_pool_name for run in _children(UUID(record["flow_run_id"]))}
    assert runs == {"source": POOLS["cpu"], "double": POOLS["gpu"], "total": POOLS["cpu"]}


def test_a_run_whose_workers_and_processes_die_is_marked_crashed_running_or_cancelling(cluster, api):
    from prefect.deployments import run_deployment
    from prefect.states import Cancelling

    from flows.dead_runs import AUTOMATION_NAME, clear, watch

    watch(WITHIN_S)
    slow = ["source.delay_s=900", "double.delay_s=0", "total.delay_s=0", "run.stage_deployments={}"]
    parent = run_deployment("kept-pipeline/pipeline", parameters={"pipeline": TOY, "overrides": slow}, timeout=0,
                            as_subflow=False)

    def both_running():
        with _client() as client:
            top = client.read_flow_run(parent.id)
        kids = [k for k in _children(parent.id) if k.state.is_running() and k.infrastructure_pid]
        return (top, kids[0]) if top.state.is_running() and top.infrastructure_pid and kids else None

    top, source = _wait("the trigger and its source stage running", both_running, RUN_TIMEOUT_S, cluster.worker_logs)
    _wait("a heartbeat of the source stage", lambda: _heartbeats(source.id), 120)
    cluster.kill_workers()  # first, so that no worker sees its process die and reports it itself
    for run in (top, source):
        _kill_group(int(str(run.infrastructure_pid).rsplit(":", 1)[-1]))
    with _client() as client:
        client.set_flow_run_state(parent.id, Cancelling(), force=True)  # a cancel nobody can carry out

    def state_of(run_id):
        with _client() as client:
            return client.read_flow_run(run_id).state

    # after the last sign of life: WITHIN_S, plus the server's evaluation of proactive triggers
    assert _wait("the dead stage Crashed and the dead cancelling trigger Cancelled",
                 lambda: state_of(source.id).is_crashed() and state_of(parent.id).is_cancelled(),
                 WITHIN_S + 3 * HEARTBEAT_S + 120, lambda: f"{state_of(parent.id)!r} {state_of(source.id)!r}")
    assert state_of(source.id).message == "marked Crashed: no heartbeat for 45 s (its process or worker died)"
    assert "no heartbeat for 45 s after the cancel" in state_of(parent.id).message
    with _client() as client:
        assert [a.name for a in client.read_automations_by_name(AUTOMATION_NAME)] == [AUTOMATION_NAME]
        late = run_deployment("kept-stage/stage", parameters={"stage": "source", "pipeline": TOY}, timeout=0,
                              as_subflow=False)  # no worker left: it would wait for good
    assert clear(str(late.id)) == "Scheduled"
    assert state_of(late.id).is_crashed()


def _heartbeats(flow_run_id: UUID) -> list:
    from prefect.events.filters import EventFilter, EventNameFilter, EventResourceFilter

    with _client() as client:
        page = client.read_events(filter=EventFilter(event=EventNameFilter(name=["prefect.flow-run.heartbeat"]),
                                                     resource=EventResourceFilter(id=[f"prefect.flow-run.{flow_run_id}"])),
                                  limit=10)
    return list(page.events)

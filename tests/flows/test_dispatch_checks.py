"""Dispatching stages to work pools (issue 35, point 6), the fast checks: the pull step that finds the checkout
on the worker, the worker's refusal of a store that is not the trigger's, the stage -> deployment map, and that
none of it is in any key. The run through a server, two pools and two workers is tests/flows/test_dispatch.py."""

from __future__ import annotations

import asyncio
import json
import os
from pathlib import Path

import pytest
import yaml

from flows import dispatch
from flows.deploy_steps import kept_checkout
from flows.dispatch import WorkerStoreError, stage_deployments, store_for_this_run
from kept_lib.engine.store_identity import STORE_ID_FILE, ensure_store_id

REPO = Path(__file__).parents[2]
TOY = "toy_kept.graph:TOY"


def _fake_checkout(folder: Path) -> Path:
    (folder / "flows").mkdir(parents=True)
    (folder / "prefect.yaml").write_text("name: kept\n")
    (folder / "flows" / "stage_flow.py").write_text("")
    return folder


# ------------------------------------------------------------------------------------------ the checkout


def test_the_pull_step_finds_the_checkout_on_the_worker(tmp_path, monkeypatch):
    monkeypatch.delenv("KEPT_REPO", raising=False)
    assert kept_checkout() == {"directory": str(REPO)}  # the checkout of the kept package this process imports
    other = _fake_checkout(tmp_path / "elsewhere")
    monkeypatch.setenv("KEPT_REPO", str(other))
    assert kept_checkout() == {"directory": str(other)}
    monkeypatch.setenv("KEPT_REPO", str(tmp_path))
    with pytest.raises(ValueError) as e:
        kept_checkout()
    message = str(e.value)
    assert message.startswith(f"kept: $KEPT_REPO on worker ") and f"is {tmp_path}, not a kept checkout" in message
    assert "no prefect.yaml or flows/stage_flow.py there" in message and "\n" not in message


def test_prefect_yaml_resolves_the_checkout_when_the_run_starts_not_at_deploy_time(tmp_path, monkeypatch):
    """`prefect deploy` templates ``{{ $VAR }}`` from the deployer's environment: the pull steps have none, so
    they reach the server as written; Prefect's own step runner then resolves them on the worker."""
    from prefect.deployments.steps.core import run_steps
    from prefect.settings import PREFECT_API_URL, temporary_settings
    from prefect.utilities.templating import apply_values

    pull = yaml.safe_load((REPO / "prefect.yaml").read_text())["pull"]
    monkeypatch.setenv("KEPT_REPO", "/the/deployers/checkout")
    assert apply_values(pull, {}, remove_notset=False) == pull  # what `prefect deploy` does to them
    worker_checkout = _fake_checkout(tmp_path / "worker-checkout")
    monkeypatch.setenv("KEPT_REPO", str(worker_checkout))
    monkeypatch.chdir(tmp_path)  # the step changes directory; restored after the test
    with temporary_settings({PREFECT_API_URL: "http://127.0.0.1:9/api"}):  # never called: nothing to look up
        outputs = asyncio.run(run_steps(pull))
    assert Path.cwd() == worker_checkout.resolve()
    assert outputs["checkout"] == {"directory": str(worker_checkout.resolve())}


# ------------------------------------------------------------------------------------------ the store


def test_a_dispatched_stage_uses_the_workers_store_only_if_it_is_the_triggers(tmp_path, monkeypatch):
    shared = tmp_path / "shared"
    shared_id = ensure_store_id(shared)
    other = tmp_path / "other"
    ensure_store_id(other)
    monkeypatch.delenv("KEPT_ARTIFACTS", raising=False)
    assert store_for_this_run(TOY, [], [], str(shared), shared_id) == str(shared)  # the root the trigger sent
    monkeypatch.setenv("KEPT_ARTIFACTS", str(shared))
    assert store_for_this_run(TOY, [], [], "/the/triggers/mount", shared_id) == str(shared)  # the worker's mount
    monkeypatch.setenv("KEPT_ARTIFACTS", str(other))
    with pytest.raises(WorkerStoreError) as e:
        store_for_this_run(TOY, [], [], str(shared), shared_id)
    assert str(e.value).startswith(f"kept: the artifact store {other} ($KEPT_ARTIFACTS on worker ")
    assert f"holds store id" in str(e.value) and f"not {shared_id[:12]}" in str(e.value) and "\n" not in str(e.value)
    monkeypatch.setenv("KEPT_ARTIFACTS", str(tmp_path / "fresh"))  # a worker whose store is an empty folder
    with pytest.raises(WorkerStoreError, match=f"has no {STORE_ID_FILE}"):
        store_for_this_run(TOY, [], [], str(shared), shared_id)
    assert not (tmp_path / "fresh").exists()


def test_a_deployment_run_that_names_no_store_refuses_the_workers_own_artifacts(tmp_path, monkeypatch):
    monkeypatch.delenv("KEPT_ARTIFACTS", raising=False)
    assert store_for_this_run(TOY, [], [], None, None) is None  # in-process (kept run): kept's usual choice
    monkeypatch.setattr(dispatch, "in_deployment_run", lambda: True)
    with pytest.raises(WorkerStoreError) as e:
        store_for_this_run(TOY, [], [], None, None)
    assert "names no artifact store and KEPT_ARTIFACTS is not set on worker" in str(e.value)
    assert "never used" in str(e.value) and "\n" not in str(e.value)
    assert store_for_this_run(TOY, [], [f"store.root={tmp_path}"], None, None) is None  # the config names one
    assert store_for_this_run(TOY, [], [], str(tmp_path / "s"), None) == str(tmp_path / "s")  # --param store=
    monkeypatch.setenv("KEPT_ARTIFACTS", str(tmp_path))
    assert store_for_this_run(TOY, [], [], None, None) is None


def test_the_stage_flow_refuses_a_foreign_store_before_writing_anything(tmp_path, monkeypatch):
    from flows.stage_flow import stage_flow

    shared, worker = tmp_path / "shared", tmp_path / "worker"
    shared_id = ensure_store_id(shared)
    ensure_store_id(worker)
    monkeypatch.setenv("KEPT_ARTIFACTS", str(worker))
    with pytest.raises(WorkerStoreError, match=r"^kept: the artifact store .*worker \(\$KEPT_ARTIFACTS"):
        stage_flow.fn("source", overrides=["source.delay_s=0"], pipeline=TOY, store=str(shared), store_id=shared_id)
    assert sorted(p.name for p in worker.iterdir()) == [STORE_ID_FILE]  # no run record, no artifact


# ------------------------------------------------------------------------------------------ where stages go


def test_stages_go_to_the_deployment_the_run_config_names():
    from kept_lib.engine.run_config import KEPT_GPU_STAGES, RunConfig
    from kept_lib.pipeline import KEPT

    chosen = stage_deployments(KEPT.graph.names, RunConfig())
    assert {s for s, d in chosen.items() if d == "kept-stage/stage-gpu"} == set(KEPT_GPU_STAGES)
    assert {s for s, d in chosen.items() if d == "kept-stage/stage"} == {
        "dataset", "split", "clips", "retrieve", "backbone", "baselines", "evaluate"}
    toy = ["source", "double", "total", "flaky"]
    with pytest.raises(ValueError, match=r"^run.stage_deployments names encoder, kb, .*not stages of this pipeline "
                                         r"\(stages: source, double, total, flaky\)"):
        stage_deployments(toy, RunConfig())
    assert set(stage_deployments(toy, RunConfig(stage_deployments={})).values()) == {"kept-stage/stage"}
    with pytest.raises(ValueError, match=r"^run.stage_deployments.double: 'gpu' is not a deployment name"):
        stage_deployments(toy, RunConfig(stage_deployments={"double": "gpu"}))
    with pytest.raises(ValueError, match=r"^run.default_deployment: 'a/b/c' is not a deployment name"):
        stage_deployments(toy, RunConfig(stage_deployments={}, default_deployment="a/b/c"))


def test_dispatch_settings_move_no_key_and_no_config_digest():
    from kept_lib.engine.dag import load_definition, plan
    from kept_lib.engine.lineage import config_digest

    definition = load_definition(TOY)
    local = definition.load_config([], [])
    sent = definition.load_config([], ["run.dispatch=deployments", "run.stage_deployments={double: x/gpu}",
                                       "run.default_deployment=x/cpu"])
    assert sent.run.dispatch == "deployments" and sent.run.stage_deployments == {"double": "x/gpu"}
    assert [(s.name, s.key) for s in plan(definition.graph, sent).stages] == \
        [(s.name, s.key) for s in plan(definition.graph, local).stages]
    assert config_digest(sent.model_dump(mode="json")) == config_digest(local.model_dump(mode="json"))


def test_the_deployments_send_the_pipeline_to_the_cpu_pool_with_dispatch_on():
    deployments = {d["name"]: d for d in yaml.safe_load((REPO / "prefect.yaml").read_text())["deployments"]}
    assert deployments["pipeline"]["parameters"]["dispatch"] == "deployments"
    assert deployments["pipeline"]["work_pool"]["name"] == "kept-process"
    assert deployments["pipeline-one-process"]["parameters"]["dispatch"] == "local"
    assert deployments["pipeline-one-process"]["work_pool"]["name"] == "kept-gpu"
    from kept_lib.engine.run_config import CPU_STAGE_DEPLOYMENT, GPU_STAGE_DEPLOYMENT

    flow_name = "kept-stage"  # flows/stage_flow.py's flow
    assert {CPU_STAGE_DEPLOYMENT, GPU_STAGE_DEPLOYMENT} == {f"{flow_name}/{deployments[n]['name']}" for n in ("stage", "stage-gpu")}
    assert (deployments["stage"]["work_pool"]["name"], deployments["stage-gpu"]["work_pool"]["name"]) == ("kept-process", "kept-gpu")


def test_the_store_override_keeps_a_path_one_string():
    from kept_lib.engine.config_loading import parse_override

    odd = "/mnt/a: b #c/'d\""
    assert parse_override(dispatch.store_override(odd)) == (["store", "root"], odd)
    assert json.loads(dispatch.store_override(odd).partition("=")[2]) == odd


@pytest.mark.parametrize("argv, problem", [
    (["watch", "--within", "30"], "--within must exceed the heartbeat interval"),
    (["clear", "not-a-run"], "flow_run_id: 'not-a-run' is not a flow run id"),
])
def test_the_dead_runs_tool_refuses_bad_arguments_before_calling_the_server(argv, problem, capsys):
    from flows.dead_runs import main

    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and problem in capsys.readouterr().err


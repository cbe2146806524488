"""prefect.yaml: every deployment's entrypoint imports, is a flow, and its parameters validate; no deployment is per stage."""

from pathlib import Path

import pytest
import yaml

from kept_lib.pipeline import KEPT

REPO = Path(__file__).parents[2]


def _deployments():
    return yaml.safe_load((REPO / "prefect.yaml").read_text())["deployments"]


def _flow_of(dep):
    import importlib.util

    path, _, func = dep["entrypoint"].partition(":")
    spec = importlib.util.spec_from_file_location(f"_dep_{dep['name'].replace('-', '_')}", REPO / path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return getattr(module, func)


@pytest.mark.parametrize("dep", _deployments(), ids=lambda d: d["name"])
def test_entrypoint_imports_and_parameters_validate(dep):
    from prefect import Flow

    flow = _flow_of(dep)
    assert isinstance(flow, Flow)
    params = dep.get("parameters") or {}
    if "stage" in flow.parameters.properties:  # the any-stage deployments take the stage at run time
        assert "stage" not in params
        for name in KEPT.graph.names:
            flow.validate_parameters({**params, "stage": name})
    else:
        flow.validate_parameters(params)
    assert dep["work_pool"]["name"]


def test_every_stage_deploys_through_one_flow_and_no_deployment_names_a_stage():
    """A new stage needs no prefect.yaml edit: the stage deployments run flows/stage_flow.py:stage_flow, which
    takes the stage's name (checked against the DAG when it runs), and prefect.yaml's deployments name no stage."""
    from flows.stage_flow import check_stage_name
    from kept_lib import KEPT_PIPELINE

    deployments = _deployments()
    stage_deployments = [d for d in deployments if d["entrypoint"] == "flows/stage_flow.py:stage_flow"]
    assert {d["name"] for d in stage_deployments} == {"stage", "stage-gpu"}
    assert {d["work_pool"]["name"] for d in stage_deployments} == {"kept-process", "kept-gpu"}
    assert not {d["name"].replace("-", "_") for d in deployments} & set(KEPT.graph.names)
    assert all(check_stage_name(KEPT_PIPELINE, name) == name for name in KEPT.graph.names)
    with pytest.raises(ValueError, match=r"unknown stage 'rerank'; stages: dataset, split, clips"):
        check_stage_name(KEPT_PIPELINE, "rerank")
    assert "pipeline" in {d["name"] for d in deployments}


def test_tasks_and_single_stage_flows_are_derived_from_the_dag():
    from flows.single_stage import single_stage_flow
    from tasks.stage_tasks import TASKS

    assert [single_stage_flow(name).name for name in KEPT.graph.names] == [f"kept-{n.replace('_', '-')}" for n in KEPT.graph.names]
    with pytest.raises(ValueError, match="unknown stage 'rerank'"):
        single_stage_flow("rerank")
    assert all(name in TASKS and TASKS[name].name == name for name in KEPT.graph.names)


def test_ci_runs_the_readme_test_command():
    readme = (REPO / "README.md").read_text()
    ci = (REPO / ".ci" / "run").read_text()
    test_cmd = next(line.strip() for line in ci.splitlines() if "pytest" in line)
    assert test_cmd in readme

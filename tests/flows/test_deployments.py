"""prefect.yaml: every deployment's entrypoint imports, is a flow, and its parameters validate."""

from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).parents[2]


def _deployments():
    return yaml.safe_load((REPO / "prefect.yaml").read_text())["deployments"]


@pytest.mark.parametrize("dep", _deployments(), ids=lambda d: d["name"])
def test_entrypoint_imports_and_parameters_validate(dep):
    import importlib.util

    from prefect import Flow

    path, _, func = dep["entrypoint"].partition(":")
    spec = importlib.util.spec_from_file_location(f"_dep_{dep['name'].replace('-', '_')}", REPO / path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    flow = getattr(module, func)
    assert isinstance(flow, Flow)
    flow.validate_parameters(dep.get("parameters") or {})
    assert dep["work_pool"]["name"]


def test_the_stage_deployments_are_exactly_the_dags_stages():
    """prefect.yaml stays a file a team edits; every stage of the DAG has its single-stage deployment,
    pointing at the flow derived for it, and no deployment names a stage the DAG lacks."""
    from kept_lib.pipeline import KEPT

    stage_deployments = {d["name"]: d["entrypoint"] for d in _deployments() if d["entrypoint"].startswith("flows/single_stage.py:")}
    assert stage_deployments == {s.replace("_", "-"): f"flows/single_stage.py:{s}_flow" for s in KEPT.graph.names}
    assert "pipeline" in {d["name"] for d in _deployments()}


def test_tasks_and_single_stage_flows_are_derived_from_the_dag():
    from flows.single_stage import STAGE_FLOWS
    from kept_lib.pipeline import KEPT
    from tasks.stage_tasks import TASKS

    assert list(STAGE_FLOWS) == KEPT.graph.names
    assert all(name in TASKS and TASKS[name].name == name for name in KEPT.graph.names)


def test_ci_runs_the_readme_test_command():
    readme = (REPO / "README.md").read_text()
    ci = (REPO / ".ci" / "run").read_text()
    test_cmd = next(line.strip() for line in ci.splitlines() if "pytest" in line)
    assert test_cmd in readme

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


def test_every_stage_has_a_deployment():
    from kept_lib.graph import STAGES

    names = {d["name"] for d in _deployments()}
    assert {s.replace("_", "-") for s in STAGES.names} | {"pipeline"} <= names


def test_ci_runs_the_readme_test_command():
    readme = (REPO / "README.md").read_text()
    ci = (REPO / ".ci" / "run").read_text()
    test_cmd = next(line.strip() for line in ci.splitlines() if "pytest" in line)
    assert test_cmd in readme

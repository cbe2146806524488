"""The pipeline machinery end to end, through `kept` in fresh processes, on the four-stage toy graph."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from _smoke import with_prefect_api

pytestmark = [pytest.mark.prefect, pytest.mark.slow]

ASSETS = Path(__file__).parents[1] / "assets"
REPO = Path(__file__).parents[2]


@pytest.fixture(scope="module")
def prefect_home(tmp_path_factory):
    return tmp_path_factory.mktemp("prefect-home")


@pytest.fixture
def toy(tmp_path, prefect_home):
    shutil.copytree(ASSETS / "toy_kept", tmp_path / "toy_kept")
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO)]),
        "KEPT_ARTIFACTS": str(tmp_path / "store"),
        "PREFECT_HOME": str(prefect_home),
    }
    env = with_prefect_api(env)

    def kept(*args, check=True):
        cmd = [sys.executable, "-m", "flows.cli", *args[:1], *(["--pipeline", "toy_kept.graph:TOY"] if args[0] in ("run", "plan", "show", "lineage") else []), *args[1:]]
        proc = subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300)
        if check and proc.returncode != 0:
            raise AssertionError(f"kept {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
        return proc

    kept.root = tmp_path
    return kept


def latest(root: Path) -> dict[str, dict]:
    run = json.loads((root / "store" / "_runs" / "latest.json").read_text())
    return {s["stage"]: s for s in run["stages"]}


def test_second_run_reuses_everything_and_is_much_faster(toy):
    slow = ["source.delay_s=2", "double.delay_s=2", "total.delay_s=2"]  # a stage that does real work
    toy("run", *slow)
    first = latest(toy.root)
    assert {s: r["status"] for s, r in first.items()} == {"source": "computed", "double": "computed", "total": "computed"}
    toy("run", *slow)
    second = latest(toy.root)
    assert {s: r["status"] for s, r in second.items()} == {"source": "reused", "double": "reused", "total": "reused"}
    for stage in first:
        assert second[stage]["key"] == first[stage]["key"]
        assert second[stage]["seconds"] * 10 <= first[stage]["seconds"], (stage, first[stage], second[stage])
    out = toy("lineage", "total", *slow).stdout  # the artifact this config plans
    lines = out.strip().splitlines()
    assert lines[0].startswith("total ") and "reused" in lines[0]
    assert "double" in lines[1] and "source" in lines[2]


def test_config_and_code_changes_recompute_stage_and_descendants_only(toy):
    toy("run")
    toy("run", "double.factor=3")
    assert {s: r["status"] for s, r in latest(toy.root).items()} == {"source": "reused", "double": "computed", "total": "computed"}
    total = json.loads(next((toy.root / "store" / "total").glob(f"{latest(toy.root)['total']['key']}/total.json")).read_text())
    assert total["total"] == 3 * sum(range(5))
    helpers = toy.root / "toy_kept" / "helpers.py"
    helpers.write_text(helpers.read_text() + "\n\ndef unused():\n    return 0\n")
    toy("run", "double.factor=3")
    assert {s: r["status"] for s, r in latest(toy.root).items()} == {"source": "reused", "double": "computed", "total": "computed"}


def test_force_single_stage_and_damaged_artifact(toy):
    toy("run")
    toy("run", "--stage", "double", "--force", "double")
    statuses = {s: r["status"] for s, r in latest(toy.root).items()}
    assert statuses == {"source": "reused", "double": "forced"}
    key = latest(toy.root)["double"]["key"]
    (toy.root / "store" / "double" / key / "values.json").unlink()  # Prefect still has the cache record
    toy("run")
    statuses = {s: r["status"] for s, r in latest(toy.root).items()}
    assert statuses == {"source": "reused", "double": "repaired", "total": "reused"}


def test_failure_mid_write_leaves_nothing_and_next_run_recomputes(toy):
    proc = toy("run", "flaky.enabled=true", "flaky.fail_midway=true", check=False)
    assert proc.returncode != 0
    assert "failed half-way" in proc.stderr + proc.stdout
    flaky_dir = toy.root / "store" / "flaky"
    assert [p for p in flaky_dir.iterdir() if not p.name.startswith(".")] == []
    assert not list((flaky_dir / ".tmp").iterdir())
    run = json.loads((toy.root / "store" / "_runs" / "latest.json").read_text())
    assert run["status"] == "failed"
    toy("run", "flaky.enabled=true")
    assert latest(toy.root)["flaky"]["status"] == "computed"


def test_bad_config_fails_before_any_work(toy):
    proc = toy("run", "source.n=0", check=False)
    assert proc.returncode == 2
    assert "source.n" in proc.stderr and "greater than or equal to 1" in proc.stderr
    assert not (toy.root / "store").exists()
    proc = toy("run", "--stage", "nope", check=False)
    assert proc.returncode != 0 and "unknown stage 'nope'" in proc.stderr

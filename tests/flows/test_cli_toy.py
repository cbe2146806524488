"""The pipeline machinery end to end, through `kept` in this process (tests/flows/_inprocess.py), on the
four-stage toy graph, with the session's shared Prefect server."""

import json
import shutil
import sys
from pathlib import Path

import pytest
from _inprocess import isolate_env, kept_main
from _smoke import SHARED_SERVER

pytestmark = [pytest.mark.prefect, pytest.mark.slow]

ASSETS = Path(__file__).parents[1] / "assets"


def _forget_toy_modules() -> None:
    """Each test has its own copy of toy_kept (one edits it): drop the modules and the code-version
    caches (source folders, parsed files) of the previous copy."""
    import kept_lib.engine.codeversion

    for name in [m for m in sys.modules if m == "toy_kept" or m.startswith("toy_kept.")]:
        del sys.modules[name]
    for obj in vars(kept_lib.engine.codeversion).values():
        if callable(getattr(obj, "cache_clear", None)):
            obj.cache_clear()


@pytest.fixture
def toy(tmp_path, monkeypatch, capfd):
    shutil.copytree(ASSETS / "toy_kept", tmp_path / "toy_kept")
    url = SHARED_SERVER.url()
    if url is None:
        pytest.skip("no Prefect server for this session")
    _forget_toy_modules()
    monkeypatch.syspath_prepend(str(tmp_path))
    isolate_env(monkeypatch, tmp_path / "store", tmp_path / "prefect-home", api_url=url)
    monkeypatch.chdir(tmp_path)

    def kept(*args, check=True):
        argv = [*args[:1], *(["--pipeline", "toy_kept.graph:TOY"] if args[0] in ("run", "plan", "show", "lineage") else []), *args[1:]]
        rc, out, err = kept_main(capfd, *argv, api_url=url)
        if check and rc != 0:
            raise AssertionError(f"kept {' '.join(args)} failed ({rc}):\n{out}\n{err}")
        return rc, out, err

    kept.root = tmp_path
    yield kept
    _forget_toy_modules()


def latest(root: Path) -> dict[str, dict]:
    run = json.loads((root / "store" / "_runs" / "latest.json").read_text())
    return {s["stage"]: s for s in run["stages"]}


def _record_stage_bodies(monkeypatch) -> list[str]:
    """Every toy stage body starts with ``time.sleep``: route each module's ``time`` to a recorder, so a
    test sees which bodies ran (stages run in this process's worker threads)."""
    import types

    import toy_kept.double
    import toy_kept.source
    import toy_kept.total

    calls: list[str] = []
    for module in (toy_kept.source, toy_kept.double, toy_kept.total):
        name = module.__name__.rsplit(".", 1)[1]
        monkeypatch.setattr(module, "time", types.SimpleNamespace(sleep=lambda _s, name=name: calls.append(name)))
    return calls


def test_second_run_reuses_everything_and_runs_no_stage_body(toy, monkeypatch):
    calls = _record_stage_bodies(monkeypatch)
    toy("run")
    first = latest(toy.root)
    assert {s: r["status"] for s, r in first.items()} == {"source": "computed", "double": "computed", "total": "computed"}
    assert sorted(calls) == ["double", "source", "total"]  # the recorder sees the bodies that run
    calls.clear()
    toy("run")
    second = latest(toy.root)
    assert {s: r["status"] for s, r in second.items()} == {"source": "reused", "double": "reused", "total": "reused"}
    assert calls == []  # a reuse reads the manifest; it never runs the stage's code
    for stage in first:
        assert second[stage]["key"] == first[stage]["key"]
    out = toy("lineage", "total")[1]  # the artifact this config plans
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
    (toy.root / "store" / "double" / key / "values.json").unlink()  # the manifest still lists it
    toy("run")
    statuses = {s: r["status"] for s, r in latest(toy.root).items()}
    assert statuses == {"source": "reused", "double": "repaired", "total": "reused"}


def test_failure_mid_write_leaves_nothing_and_next_run_recomputes(toy):
    with pytest.raises(RuntimeError, match="failed half-way"):
        toy("run", "flaky.enabled=true", "flaky.fail_midway=true", check=False)
    flaky_dir = toy.root / "store" / "flaky"
    assert [p for p in flaky_dir.iterdir() if not p.name.startswith(".")] == []
    assert not list((flaky_dir / ".tmp").iterdir())
    run = json.loads((toy.root / "store" / "_runs" / "latest.json").read_text())
    assert run["status"] == "failed"
    toy("run", "flaky.enabled=true")
    assert latest(toy.root)["flaky"]["status"] == "computed"


def test_bad_config_fails_before_any_work(toy):
    rc, _, err = toy("run", "source.n=0", check=False)
    assert rc == 2
    assert "source.n" in err and "greater than or equal to 1" in err
    assert not (toy.root / "store").exists()
    rc, _, err = toy("run", "--stage", "nope", check=False)
    assert rc != 0 and "unknown stage 'nope'" in err


SQUARE = '''from kept_lib.engine.stage_api import stage


@stage("square", sections=("double",), description="every doubled number squared")
def run_square(ctx, double):
    values = double.read_json("values.json")
    ctx.write_json("values.json", [v * v for v in values])
    return {"n": len(values)}
'''


def test_adding_a_stage_is_its_module_plus_one_line_of_the_dag(toy):
    """The stage recipe (docs/adding-a-stage.md): write the module, add one `stage(...)` line to the DAG.
    Planning, the Prefect task, the flow, single-stage runs and lineage pick it up; no other file changes,
    and every existing stage keeps its key."""
    toy("run")
    before = {s: r["key"] for s, r in latest(toy.root).items()}
    (toy.root / "toy_kept" / "square.py").write_text(SQUARE)
    graph = toy.root / "toy_kept" / "graph.py"
    text = graph.read_text()
    graph.write_text(text.replace("from toy_kept.total import run_total\n",
                                  "from toy_kept.square import run_square\nfrom toy_kept.total import run_total\n")
                     .replace("    stage(run_total, double)\n", "    stage(run_total, double)\n    stage(run_square, double)\n"))
    _forget_toy_modules()
    out = toy("plan")[1]
    assert "square" in out
    toy("run")
    after = latest(toy.root)
    assert {s: r["status"] for s, r in after.items()} == {"source": "reused", "double": "reused", "total": "reused",
                                                         "square": "computed"}
    assert {s: after[s]["key"] for s in before} == before
    square = json.loads((toy.root / "store" / "square" / after["square"]["key"] / "values.json").read_text())
    assert square == [(2 * v) ** 2 for v in range(5)]
    toy("run", "--stage", "square", "--force", "square")
    assert {s: r["status"] for s, r in latest(toy.root).items()} == {"source": "reused", "double": "reused", "square": "forced"}
    lines = toy("lineage", "square")[1].strip().splitlines()
    assert lines[0].startswith("square ") and "double" in lines[1] and "source" in lines[2]


def test_the_prefect_run_is_named_tagged_and_stage_artifacts_hang_on_their_task_runs(toy):
    from uuid import UUID

    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId, FlowRunFilter, FlowRunFilterId
    from prefect.settings import PREFECT_API_URL, temporary_settings

    toy("run", "source.delay_s=0", "double.delay_s=0", "total.delay_s=0", "--force", "double")
    record = json.loads((toy.root / "store" / "_runs" / "latest.json").read_text())
    digest_tag = f"kept-config:{record['config_digest'][:12]}"
    with temporary_settings({PREFECT_API_URL: SHARED_SERVER.url()}), get_client(sync_client=True) as client:
        flow_run = client.read_flow_run(UUID(record["flow_run_id"]))
        task_runs = client.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[flow_run.id])))
        artifacts = client.read_artifacts(artifact_filter=ArtifactFilter(
            flow_run_id=ArtifactFilterFlowRunId(any_=[flow_run.id])))
    assert flow_run.name == f"kept-{record['run_id']}"  # not a random "denim-otter"
    assert {"kept", digest_tag, "kept-stage:source", "kept-stage:double", "kept-stage:total"} <= set(flow_run.tags)
    by_name = {t.name: t for t in task_runs}
    assert set(by_name) == {"source", "double", "total"}
    for name, task_run in by_name.items():  # no concurrency limit: no tags, and no slot to ask for
        assert not {f"kept-stage:{name}", digest_tag} & set(task_run.tags)
    stage_artifacts = {a.key: a for a in artifacts if a.key in ("kept-source", "kept-double", "kept-total")}
    assert set(stage_artifacts) == {"kept-source", "kept-double", "kept-total"}
    for key, artifact in stage_artifacts.items():
        assert artifact.task_run_id == by_name[key.removeprefix("kept-")].id  # on its task run, not null


def test_a_stage_with_a_tag_concurrency_limit_runs_under_it(toy):
    """Task runs carry their kept tags where the server holds a tag limit for one (flows/runner.py), so the
    limit applies to that stage; the other stages ask for no slot."""
    from uuid import UUID

    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings({PREFECT_API_URL: SHARED_SERVER.url()}), get_client(sync_client=True) as client:
        client.create_concurrency_limit(tag="kept-stage:double", concurrency_limit=1)
    try:
        toy("run", "source.delay_s=0", "double.delay_s=0", "total.delay_s=0", "--force", "double")
    finally:
        with temporary_settings({PREFECT_API_URL: SHARED_SERVER.url()}), get_client(sync_client=True) as client:
            client.delete_concurrency_limit_by_tag("kept-stage:double")
    record = json.loads((toy.root / "store" / "_runs" / "latest.json").read_text())
    with temporary_settings({PREFECT_API_URL: SHARED_SERVER.url()}), get_client(sync_client=True) as client:
        task_runs = client.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[UUID(record["flow_run_id"])])))
    tags = {t.name: set(t.tags) for t in task_runs}
    assert {"kept-stage:double", f"kept-config:{record['config_digest'][:12]}"} <= tags["double"]
    assert not any(tag.startswith("kept-") for tag in tags["source"] | tags["total"])

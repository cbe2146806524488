"""A stage's inputs are its function's parameters: the DAG binds them by name when it is traced and checks
them at plan time (a new stage on the real pipeline: tests/flows/test_adding_a_stage.py)."""

import inspect
import shutil
import sys
from pathlib import Path

import pytest

from kept_lib.engine.config_loading import load_config
from kept_lib.engine.stage_api import ArtifactView, StageContext, StageInputError, stage
from kept_lib.engine.dag import DagError, PipelineDefinition, plan
from tests.support.imports import importable_from

ASSETS = Path(__file__).parents[1] / "assets"


@pytest.fixture
def importable(tmp_path, monkeypatch):
    """``tmp_path`` on sys.path with a private copy of the toy pipeline; the modules imported from it are
    forgotten after (only those: a library module imported meanwhile stays, as re-importing it may not be safe)."""
    shutil.copytree(ASSETS / "toy_kept", tmp_path / "toy_kept")
    for name in [m for m in sys.modules if m.startswith("toy_kept")]:
        monkeypatch.delitem(sys.modules, name)
    with importable_from(tmp_path, monkeypatch):
        yield tmp_path


def _toy_graph(tmp_path: Path, old: str, new: str) -> PipelineDefinition:
    graph = tmp_path / "toy_kept" / "graph.py"
    text = graph.read_text()
    assert old in text
    graph.write_text(text.replace(old, new))
    from toy_kept.graph import TOY

    return TOY


@pytest.mark.parametrize("line, names", [
    ("stage(run_total, source)", ["(source)", "run_total(ctx, double)", "source is not a parameter", "no parent for double"]),
    ("stage(run_total, dbl=double)", ["(dbl=double)", "run_total(ctx, double)", "dbl is not a parameter"]),
    ("stage(run_total)", ["(no parents)", "run_total(ctx, double)", "no parent for double"]),
    ("stage(run_total, double, source)", ["(double, source)", "run_total(ctx, double)", "source is not a parameter"]),
])
def test_a_dag_line_that_does_not_fit_its_stage_fails_at_plan_time_naming_both_sides(importable, line, names):
    toy = _toy_graph(importable, "stage(run_total, double)", line)
    with pytest.raises(DagError) as info:
        plan(toy.graph, load_config(toy.config_model))
    message = str(info.value)
    assert message.startswith("stage 'total': the DAG gives it ")
    assert all(n in message for n in names), message


def test_the_real_dag_checks_the_role_of_a_lora_stage(importable):
    """KEPT's DAG with Stage C's start model passed positionally (bound by its own name, stage_b) fails at plan
    time, naming what the DAG gives and what run_stage_c takes."""
    from kept_lib import pipeline

    source = inspect.getsource(pipeline)
    line = "stage(run_stage_c, dataset, clips, retrieve, start=stage_b or stage_a or base)"
    assert line in source
    (importable / "kept_wrong.py").write_text(source.replace(line, "stage(run_stage_c, stage_b, dataset, clips, retrieve)"))
    from kept_wrong import KEPT as wrong

    with pytest.raises(DagError) as info:
        plan(wrong.graph, pipeline.KEPT.load_config())
    assert str(info.value) == (
        "stage 'stage_c': the DAG gives it (stage_b, dataset, clips, retrieve) but its function is "
        "run_stage_c(ctx, start, dataset, clips, retrieve): stage_b is not a parameter of it; no parent for start")


def test_the_start_role_follows_the_ablation_switches():
    """`start=stage_b or stage_a or base` in the DAG is the one place the fallback is written."""
    from kept_lib.pipeline import KEPT

    def starts(*overrides):
        p = plan(KEPT.graph, KEPT.load_config(overrides=list(overrides)))
        return {s.name: s.inputs["start"] for s in p.stages if "start" in s.inputs}

    assert starts() == {"pretrain": "backbone", "stage_a": "pretrain", "stage_b": "stage_a", "stage_c": "stage_b"}
    assert starts("stage_a.enabled=false") == {"pretrain": "backbone", "stage_b": "pretrain", "stage_c": "stage_b"}
    assert starts("stage_b.enabled=false") == {"pretrain": "backbone", "stage_a": "pretrain", "stage_c": "stage_a"}
    assert starts("stage_a.enabled=false", "stage_b.enabled=false") == {"pretrain": "backbone", "stage_c": "pretrain"}
    assert starts("vlm.model=/weights") == {"stage_a": "backbone", "stage_b": "stage_a", "stage_c": "stage_b"}
    inputs = plan(KEPT.graph, KEPT.load_config()).get("predict").inputs
    assert inputs == {"model": "stage_c", "dataset": "dataset", "clips": "clips", "retrieve": "retrieve"}


PAIR = '''from kept_lib.engine.stage_api import stage


@stage("difference", sections=("total",), description="left minus right, number by number")
def run_difference(ctx, left, right):
    a, b = left.read_json("values.json"), right.read_json("values.json")
    ctx.write_json("values.json", [x - y for x, y in zip(a, b)])
    return {}
'''


def test_which_parent_plays_which_role_is_part_of_the_key(importable):
    """Two roles over the same two parents: swapping them is another computation, so another key."""
    (importable / "toy_kept" / "pair.py").write_text(PAIR)
    graph = importable / "toy_kept" / "graph.py"
    base = graph.read_text().replace("from toy_kept.total import run_total\n",
                                     "from toy_kept.pair import run_difference\nfrom toy_kept.total import run_total\n")

    def keys(line):
        graph.write_text(base.replace("    stage(run_total, double)\n", f"    stage(run_total, double)\n    {line}\n"))
        for name in [m for m in sys.modules if m.startswith("toy_kept")]:
            del sys.modules[name]
        from toy_kept.graph import TOY

        return {s.name: s.key for s in plan(TOY.graph, load_config(TOY.config_model)).stages}

    forward = keys("stage(run_difference, left=double, right=source)")
    again = keys("stage(run_difference, left=double, right=source)")
    swapped = keys("stage(run_difference, left=source, right=double)")
    assert forward == again
    assert forward["difference"] != swapped["difference"]
    assert {s: k for s, k in forward.items() if s != "difference"} == {s: k for s, k in swapped.items() if s != "difference"}


def test_a_direct_call_binds_inputs_from_the_context_and_names_a_missing_one(tmp_path):
    """Tests and benches call a stage with a StageContext: inputs come from ``ctx.parents`` by name, an
    explicit keyword wins, and an absent input fails when it is read, naming it."""
    seen = {}

    @stage("probe", sections=("probe",))
    def run_probe(ctx, clips, start, retrieve=None, *, option=0):
        seen.update(clips=clips, start=start, retrieve=retrieve, option=option)
        return {"start": start.key}

    clips, model = ArtifactView("clips", "c", tmp_path), ArtifactView("stage_b", "b", tmp_path)
    ctx = StageContext("probe", None, {"clips": clips, "stage_b": model}, tmp_path)
    assert run_probe(ctx, start=model, option=3) == {"start": "b"}
    assert seen == {"clips": clips, "start": model, "retrieve": None, "option": 3}
    with pytest.raises(StageInputError, match=r"stage 'probe' needs parent artifact 'start'; has \['clips', 'stage_b'\]"):
        run_probe(ctx)
    assert run_probe.inputs == ("clips", "start", "retrieve") and run_probe.optional_inputs == {"retrieve"}


def test_a_stage_function_must_have_named_inputs():
    with pytest.raises(TypeError, match=r"a stage's inputs are named parameters"):
        stage("bad", sections=("x",))(lambda ctx, *parents: {})
    with pytest.raises(TypeError, match="needs a default"):
        @stage("bad", sections=("x",))
        def run_bad(ctx, *, option):
            return {}


def test_the_kept_reference_is_written_once_and_names_the_definition():
    """`kept_lib.KEPT_PIPELINE` is how the CLI, flows and ranks name KEPT: it loads kept_lib/pipeline.py's KEPT,
    and no other module spells the reference out."""
    from kept_lib import KEPT_PIPELINE
    from kept_lib.engine.dag import load_definition
    from kept_lib.pipeline import KEPT

    assert load_definition(KEPT_PIPELINE) is KEPT
    repo = Path(__file__).parents[2]
    spelled = [str(p.relative_to(repo)) for top in ("kept_lib", "flows", "tasks", "tests") for p in (repo / top).rglob("*.py")
               if f'"{KEPT_PIPELINE}"' in p.read_text(encoding="utf-8")]
    assert spelled == ["kept_lib/__init__.py"]

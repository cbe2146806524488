"""A newcomer adds a stage to the real KEPT pipeline (docs/adding-a-stage.md) by writing its package (a config
class and a stage function) and adding three lines to kept_lib: its DAG line, its config section's field
in PipelineConfig, and their two imports. The test makes exactly those edits on copies of kept_lib/pipeline.py and
kept_lib/config.py and proves that nothing else has to change: the stage plans with its inputs, runs and is
reused; every other stage keeps its key under every shipped config; prefect.yaml's stage deployments run
it by name; no config file has to be regenerated."""

import difflib
import inspect
import json
from pathlib import Path

import pandas as pd
import pytest
import yaml

from kept_lib.engine.config_loading import dump_yaml
from kept_lib.engine.dag import plan, run_planned_stage
from kept_lib.engine.store import ArtifactStore
from tests.support.imports import importable_from

REPO = Path(__file__).parents[2]
SHIPPED = [None, *sorted((REPO / "configs").glob("*.yaml")), REPO / "tests" / "assets" / "smoke.yaml"]

# the newcomer's package: its config class next to its code, and its stage function
CONFIG = '''"""Config of the neighbour_count stage."""

from pydantic import BaseModel, ConfigDict

from kept_lib.engine.config_types import NonNegativeInt


class NeighbourCountConfig(BaseModel):
    """How many neighbours each test clip was given."""

    model_config = ConfigDict(extra="forbid")

    at_least: NonNegativeInt = 1  # a clip given fewer neighbours than this is listed in short.json
'''
STAGE = '''from kept_lib.engine.stage_api import ArtifactView, StageContext, stage


@stage("neighbour_count", sections=("retrieve", "neighbour_count"), description="neighbours per test clip")
def run_neighbour_count(ctx: StageContext, clips: ArtifactView, retrieve: ArtifactView) -> dict:
    queries = clips.read_parquet("test.parquet", ("clip_id",))
    rows = retrieve.read_parquet("test.parquet", ("clip_id", "neighbor_ids"))
    given = {cid: len(ids) for cid, ids in zip(rows["clip_id"], rows["neighbor_ids"])}
    counts = {cid: given.get(cid, 0) for cid in queries["clip_id"]}
    ctx.write_json("counts.json", counts)
    ctx.write_json("short.json", sorted(c for c, n in counts.items() if n < ctx.config.at_least))
    return {"n_queries": len(queries)}
'''
# the newcomer's edits of kept_lib: old line -> old line + the new ones
DAG_ANCHOR = "    baselines = stage(run_baselines_stage, clips, retrieve)\n"
DAG_LINE = "    stage(run_neighbour_count, clips, retrieve)\n"
CONFIG_ANCHOR = "    evaluate: EvaluateConfig = Field(default_factory=EvaluateConfig)  # metric protocols and report\n"
CONFIG_LINE = "    neighbour_count: NeighbourCountConfig = Field(default_factory=NeighbourCountConfig)  # neighbours per test clip\n"
IMPORTS = {"pipeline": "from newcomer.stage import run_neighbour_count\n",
           "config": "from newcomer.config import NeighbourCountConfig\n"}


def _add(source: str, anchor: str, line: str, import_line: str) -> str:
    assert source.count(anchor) == 1, anchor
    first_import = next(i for i, text in enumerate(source.splitlines(True)) if text.startswith("from kept_lib."))
    lines = source.replace(anchor, anchor + line).splitlines(True)
    return "".join([*lines[:first_import], import_line, *lines[first_import:]])


def _added_lines(old: str, new: str) -> list[str]:
    diff = list(difflib.ndiff(old.splitlines(True), new.splitlines(True)))
    assert not [d for d in diff if d.startswith("- ")], "the newcomer only adds lines"
    return [d[2:] for d in diff if d.startswith("+ ")]


@pytest.fixture
def kept_plus(tmp_path, monkeypatch):
    """KEPT with the newcomer's stage: ``kept_plus:KEPT`` (its pipeline module) on ``tmp_path``."""
    from kept_lib import config, pipeline

    (tmp_path / "newcomer").mkdir()
    (tmp_path / "newcomer" / "__init__.py").write_text("")
    (tmp_path / "newcomer" / "config.py").write_text(CONFIG)
    (tmp_path / "newcomer" / "stage.py").write_text(STAGE)
    config_src, pipeline_src = inspect.getsource(config), inspect.getsource(pipeline)
    config_plus = _add(config_src, CONFIG_ANCHOR, CONFIG_LINE, IMPORTS["config"])
    pipeline_plus = _add(pipeline_src, DAG_ANCHOR, DAG_LINE, IMPORTS["pipeline"])
    assert _added_lines(config_src, config_plus) == [IMPORTS["config"], CONFIG_LINE]
    assert _added_lines(pipeline_src, pipeline_plus) == [IMPORTS["pipeline"], DAG_LINE]
    # the copies stand in for the edited files: the pipeline copy imports the config copy (the only other change)
    old_import = "from kept_lib.config import PipelineConfig\n"
    assert pipeline_plus.count(old_import) == 1
    (tmp_path / "kept_config_plus.py").write_text(config_plus)
    (tmp_path / "kept_plus.py").write_text(pipeline_plus.replace(old_import, "from kept_config_plus import PipelineConfig\n"))
    with importable_from(tmp_path, monkeypatch):
        from kept_plus import KEPT

        yield KEPT


@pytest.mark.parametrize("config_file", SHIPPED, ids=lambda p: "defaults" if p is None else p.name)
def test_every_other_stage_keeps_its_key_and_config_under_every_shipped_config(kept_plus, config_file):
    from kept_lib.pipeline import KEPT

    files = [str(config_file)] if config_file else []
    cfg, cfg_plus = KEPT.load_config(files), kept_plus.load_config(files)
    assert {k: v for k, v in cfg_plus.model_dump(mode="json").items() if k != "neighbour_count"} == cfg.model_dump(mode="json")
    before = {s.name: s.key for s in plan(KEPT.graph, cfg).stages}
    after = plan(kept_plus.graph, cfg_plus)
    assert {s.name: s.key for s in after.stages if s.name != "neighbour_count"} == before
    new = after.get("neighbour_count")
    assert new.inputs == {"clips": "clips", "retrieve": "retrieve"}
    assert new.parents == {"clips": before["clips"], "retrieve": before["retrieve"]}
    assert new.config["neighbour_count"] == {"at_least": 1}


def test_the_new_stage_runs_is_reused_and_its_section_is_a_config_section_like_any(kept_plus, tmp_path):
    from kept_lib.pipeline import KEPT

    cfg = kept_plus.load_config()
    planned = plan(kept_plus.graph, cfg)
    new = planned.get("neighbour_count")
    store = ArtifactStore(tmp_path / "store")
    test = pd.DataFrame({"clip_id": ["a", "b", "c"], "scene_name": ["s1", "s1", "s2"]})
    neighbours = pd.DataFrame({"clip_id": ["a", "c"], "neighbor_ids": [["x", "y"], ["z"]]})
    files = {"clips": {"test.parquet": test}, "retrieve": {"test.parquet": neighbours}}
    for s in planned.stages:
        if s.name in kept_plus.graph.ancestors("neighbour_count", cfg) and s.name != "neighbour_count":
            _put(store, s, files.get(s.name, {}))
    view, status = run_planned_stage(store, new, cfg, show_progress=False)
    assert status == "computed"
    assert json.loads((view.path / "counts.json").read_text()) == {"a": 2, "b": 0, "c": 1}
    assert json.loads((view.path / "short.json").read_text()) == ["b"]
    assert run_planned_stage(store, new, cfg, show_progress=False)[1] == "reused"

    # its section takes overrides and config files like any other; only its own key moves
    replanned = plan(kept_plus.graph, kept_plus.load_config(overrides=["neighbour_count.at_least=3"]))
    assert {s.name for s in replanned.stages if s.key != planned.get(s.name).key} == {"neighbour_count"}
    with pytest.raises(ValueError, match=r"neighbour_count\.at_least: .*greater than or equal to 0"):
        kept_plus.load_config(overrides=["neighbour_count.at_least=-1"])
    # `kept config` prints it; no file in configs/ is a dump of the defaults that would need regenerating
    assert "neighbour_count:\n  at_least: 1\n" in dump_yaml(cfg)
    shipped = [yaml.safe_load(p.read_text()) for p in (REPO / "configs").glob("*.yaml")]
    assert KEPT.default_config is None and kept_plus.default_config is None
    assert all(set(doc) != set(KEPT.config_model.model_fields) for doc in shipped)


def test_the_stage_deployments_run_the_new_stage_by_name(kept_plus):
    """prefect.yaml needs no edit: its stage deployments run flows/stage_flow.py:stage_flow, which takes the name."""
    from flows.stage_flow import check_stage_name, stage_flow
    from kept_lib import KEPT_PIPELINE

    deployments = yaml.safe_load((REPO / "prefect.yaml").read_text())["deployments"]
    assert not [d for d in deployments if "neighbour" in json.dumps(d)]
    for dep in (d for d in deployments if d["entrypoint"] == "flows/stage_flow.py:stage_flow"):
        stage_flow.validate_parameters({**dep["parameters"], "stage": "neighbour_count", "pipeline": "kept_plus:KEPT"})
    assert check_stage_name("kept_plus:KEPT", "neighbour_count") == "neighbour_count"
    with pytest.raises(ValueError, match="unknown stage 'neighbour_count'"):
        check_stage_name(KEPT_PIPELINE, "neighbour_count")


def _put(store: ArtifactStore, planned, files: dict[str, pd.DataFrame]) -> None:
    """An artifact at ``planned``'s key with its planned manifest fields and the given Parquet files."""

    def build(out, ckpt):
        for name, df in files.items():
            df.to_parquet(out / name, index=False)
        return {}

    fields = {"parents": planned.parents, "inputs": planned.inputs, "config": planned.config,
              "code_version": planned.code_version, "code_modules": planned.code_modules, "entry": planned.entry}
    store.compute(planned.name, planned.key, build, fields)

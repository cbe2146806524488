"""A stage's output files are declared once (``@stage(outputs=...)``, issue 38.1): a build that does not write
one fails, a stored artifact without one is not reused, and docs/contracts.md's table is the declarations'."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from kept_lib.engine.dag import StageContractError, load_definition, plan, run_planned_stage
from kept_lib.engine.manifest import missing_outputs
from kept_lib.engine.store import ArtifactStore
from kept_lib.pipeline import KEPT

REPO = Path(__file__).parents[2]
TOY = "toy_kept.graph:TOY"
NO_DELAY = ["source.delay_s=0", "double.delay_s=0", "total.delay_s=0"]


def _toy_source():
    definition = load_definition(TOY)
    cfg = definition.load_config([], NO_DELAY)
    return plan(definition.graph, cfg).get("source"), cfg


def test_every_kept_stage_declares_its_outputs():
    assert all(spec.outputs for spec in KEPT.graph.stages), [s.name for s in KEPT.graph.stages if not s.outputs]


def test_the_docs_table_is_the_declarations():
    text = (REPO / "docs" / "contracts.md").read_text(encoding="utf-8")
    shown = re.search(r"<!-- outputs:begin -->\n(.*?)\n<!-- outputs:end -->", text, re.S).group(1)
    assert shown == KEPT.graph.outputs_markdown(), (
        "docs/contracts.md's declared-outputs table is stale: paste "
        "`python -c 'from kept_lib.pipeline import KEPT; print(KEPT.graph.outputs_markdown())'`")


def test_patterns_match_relative_paths():
    files = ["index/metadata.json", "index/hnsw_cell_0000.bin", "val.parquet"]
    assert missing_outputs(["index/*", "*.parquet", "index/metadata.json"], files) == []
    assert missing_outputs(["report.html", "figures/*"], files) == ["report.html", "figures/*"]


def test_a_build_that_does_not_write_a_declared_output_fails_and_commits_nothing(tmp_path):
    source, cfg = _toy_source()
    store = ArtifactStore(tmp_path)
    broken = source.model_copy(update={"outputs": ["values.json", "report.html"]})
    with pytest.raises(StageContractError, match=r"declares output\(s\) report\.html but wrote none"):
        run_planned_stage(store, broken, cfg, show_progress=False)
    assert store.check(source.name, source.key).reason == "missing"


def test_a_stored_artifact_without_a_declared_output_is_recomputed(tmp_path):
    source, cfg = _toy_source()
    store = ArtifactStore(tmp_path)
    view, status = run_planned_stage(store, source, cfg, show_progress=False)
    assert status == "computed" and view.manifest["outputs"] == source.outputs
    declaring = source.model_copy(update={"outputs": [*source.outputs, "not-written-by-the-old-code.txt"]})
    with pytest.raises(StageContractError):  # reuse refuses the stored artifact; the rebuild cannot write it either
        run_planned_stage(store, declaring, cfg, show_progress=False)
    _, status = run_planned_stage(store, source, cfg, show_progress=False)
    assert status == "computed"  # the refused copy was moved aside, not served

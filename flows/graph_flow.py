"""A flow over any ``PipelineDefinition`` (a custom or extended stage graph), in plan order.

    kept run --pipeline mypkg.graph:MY_PIPELINE

KEPT's own DAG is spelled out in flows/pipeline.py; this flow runs the same machinery over a graph
given by reference, which is how a researcher adds stages without touching the main flow, and how the
test suite exercises caching on a small, fast graph.
"""

from __future__ import annotations

from prefect import flow

from flows.runner import PipelineRun
from tasks.stages import task_for


@flow(name="kept-graph", log_prints=True, persist_result=False)
def graph_pipeline(
    definition: str,
    config_files: list[str] | None = None,
    overrides: list[str] | None = None,
    force: list[str] | None = None,
    until: str | None = None,
) -> dict:
    """Run every planned stage of ``definition`` (``module:attr`` of a PipelineDefinition)."""
    run = PipelineRun.start(definition, config_files or [], overrides or [], force or [], until, command="kept-graph")
    with run.failing_marks_record():
        run.run_plan_in_order(task_for)
    return run.finish()

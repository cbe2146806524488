"""The deployment flow that reruns any one stage, named by a parameter: a new stage needs no prefect.yaml edit.

    prefect deployment run kept-stage/stage --param stage=clips --param upstream=reuse
    prefect deployment run kept-stage/stage-gpu --param stage=stage_c --param force=true

prefect.yaml deploys this one flow twice, on the CPU and on the GPU work pool, instead of one deployment per
stage; which stages exist is the DAG's (kept_lib/pipeline.py), read when the flow runs. ``kept run --stage``
runs the same thing in-process (flows/single_stage.py, whose per-stage flows are derived from the DAG too).
A pipeline run with ``run.dispatch=deployments`` sends each of its stages here (flows/dispatch.py), with the
store it means and the key it planned.
"""

from __future__ import annotations

from typing import Literal


from flows.dispatch import store_for_this_run, store_override
from flows.kept_flow import kept_flow
from flows.single_stage import run_single_stage
from kept_lib import KEPT_PIPELINE
from kept_lib.engine.dag import load_definition


def check_stage_name(pipeline: str, stage: str) -> str:
    """``stage`` if ``pipeline``'s DAG has it.

    Raises:
        ValueError: an unknown stage; the message lists the DAG's stages.
    """
    names = load_definition(pipeline).graph.names
    if stage not in names:
        raise ValueError(f"unknown stage {stage!r}; stages: {', '.join(names)}")
    return stage


@kept_flow(name="kept-stage", flow_run_name="{stage}", log_prints=True, persist_result=False)
def stage_flow(
    stage: str,
    config_files: list[str] | None = None,
    overrides: list[str] | None = None,
    force: bool = False,
    upstream: Literal["reuse", "compute"] = "compute",
    pipeline: str = KEPT_PIPELINE,
    store: str | None = None,
    store_id: str | None = None,
    key: str | None = None,
) -> dict:
    """Rerun ``stage`` of ``pipeline`` (KEPT unless named) on its cached parents, computing missing ones unless
    ``upstream="reuse"``; ``force`` recomputes the stage even if its artifact is stored.

    ``store`` / ``store_id`` / ``key`` are what a dispatching run sends (flows/dispatch.py): the store it means
    and the key it planned; this flow refuses to start on a worker whose store is not that one, or whose plan
    gives another key. The stage runs here, in this flow run, whatever ``run.dispatch`` says."""
    name = check_stage_name(pipeline, stage)
    root = store_for_this_run(pipeline, config_files or [], overrides or [], store, store_id)
    here = [*(overrides or []), "run.dispatch=local", *([store_override(root)] if root else [])]
    return run_single_stage(pipeline, name, config_files, here, force, upstream, expected_key=key)

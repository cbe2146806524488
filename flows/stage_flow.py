"""The deployment flow that reruns any one stage, named by a parameter: a new stage needs no prefect.yaml edit.

    prefect deployment run kept-stage/stage --param stage=clips --param upstream=reuse
    prefect deployment run kept-stage/stage-gpu --param stage=stage_c --param force=true

prefect.yaml deploys this one flow twice, on the CPU and on the GPU work pool, instead of one deployment per
stage; which stages exist is the DAG's (kept_lib/pipeline.py), read when the flow runs. ``kept run --stage``
runs the same thing in-process (flows/single_stage.py, whose per-stage flows are derived from the DAG too).
"""

from __future__ import annotations

from typing import Literal

from prefect import flow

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


@flow(name="kept-stage", flow_run_name="{stage}", log_prints=True, persist_result=False)
def stage_flow(
    stage: str,
    config_files: list[str] | None = None,
    overrides: list[str] | None = None,
    force: bool = False,
    upstream: Literal["reuse", "compute"] = "compute",
    pipeline: str = KEPT_PIPELINE,
) -> dict:
    """Rerun ``stage`` of ``pipeline`` (KEPT unless named) on its cached parents, computing missing ones unless
    ``upstream="reuse"``; ``force`` recomputes the stage even if its artifact is stored."""
    return run_single_stage(pipeline, check_stage_name(pipeline, stage), config_files, overrides, force, upstream)

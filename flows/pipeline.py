"""The KEPT pipeline flow: every stage of the DAG in kept_lib/pipeline.py (``kept_dag``), top to bottom.

Run it:
    kept run                                  # the embedded default (synthetic world, tiny Qwen2-VL)
    kept run --config configs/nuscenes.yaml   # real nuScenes + local Qwen2-VL weights
    kept run encoder.epochs=5 --force kb      # override a value, recompute one stage
    kept run --pipeline mypkg.graph:MINE      # the same flow over another PipelineDefinition

Every ``stage(...)`` call of the DAG is one stage, run in DAG order by the one executor
(kept_lib/engine/execute.py) as its Prefect task run: it reuses the artifact whose key (code + config +
parents) already sits in the store, or computes it. Stages the configuration switches off (e.g.
``stage_a.enabled=false``) come back falsy, and the next stage reads the last enabled one instead.
"""

from __future__ import annotations

from prefect import flow

from flows.runner import run_plan
from kept_lib import KEPT_PIPELINE


@flow(name="kept-pipeline", log_prints=True, persist_result=False)
def kept_pipeline(
    config_files: list[str] | None = None,
    overrides: list[str] | None = None,
    force: list[str] | None = None,
    until: str | None = None,
    pipeline: str = KEPT_PIPELINE,
) -> dict:
    """Run (or reuse) every stage of the pipeline (KEPT unless ``pipeline`` names another), or those needed for ``until``."""
    # the stages of kept_lib/pipeline.py's kept_dag, in order, each as its task run (kept_lib/engine/execute.py)
    return run_plan(pipeline, config_files or [], overrides or [], force or [], until, command="kept-pipeline")

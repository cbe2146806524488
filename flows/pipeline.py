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
With ``run.dispatch=deployments`` (the ``pipeline`` deployment's default) each stage runs instead as a flow
run of the stage deployment on the work pool that fits it, CPU or GPU (flows/dispatch.py).
"""

from __future__ import annotations

from typing import Literal


from flows.dispatch import store_for_this_run, store_override
from flows.kept_flow import kept_flow
from flows.runner import run_plan
from kept_lib import KEPT_PIPELINE


@kept_flow(name="kept-pipeline", log_prints=True, persist_result=False)
def kept_pipeline(
    config_files: list[str] | None = None,
    overrides: list[str] | None = None,
    force: list[str] | None = None,
    until: str | None = None,
    pipeline: str = KEPT_PIPELINE,
    dispatch: Literal["local", "deployments"] | None = None,
    store: str | None = None,
) -> dict:
    """Run (or reuse) every stage of the pipeline (KEPT unless ``pipeline`` names another), or those needed for ``until``.

    ``dispatch`` sets ``run.dispatch`` (None: the config's): ``deployments`` sends each stage to the work pool
    that fits it (flows/dispatch.py). ``store`` names the artifact store (a deployment run must name one, here
    or by ``$KEPT_ARTIFACTS`` / ``store.root``)."""
    overrides = [*(overrides or []), *([f"run.dispatch={dispatch}"] if dispatch else [])]
    if root := store_for_this_run(pipeline, config_files or [], overrides, store, None):
        overrides.append(store_override(root))
    # the stages of kept_lib/pipeline.py's kept_dag, in order, each as its task run (kept_lib/engine/execute.py)
    return run_plan(pipeline, config_files or [], overrides, force or [], until, command="kept-pipeline")

"""One flow per stage: run a single stage on its cached parents (reused if stored; force=True recomputes it).

    kept run --stage clips                 # = single_stage_flow("clips")(): ancestors and clips reused if stored, else computed
    kept run --stage clips --force clips   # recompute clips even if its artifact exists
    prefect deployment run kept-clips/clips --param upstream=reuse

``upstream="reuse"`` refuses to compute anything but the stage itself (an ancestor missing from the
store is an error naming it); ``"compute"`` (the default) computes missing ancestors first.
"""

from __future__ import annotations

from functools import cache
from typing import Literal

from prefect import Flow

from flows.kept_flow import kept_flow
from flows.runner import run_plan
from kept_lib import KEPT_PIPELINE
from kept_lib.engine.dag import Plan, load_definition
from kept_lib.engine.store import ArtifactStore


class MissingUpstreamError(RuntimeError):
    """A single-stage run was asked to reuse ancestors that are not in the store."""


class StageKeyMismatchError(RuntimeError):
    """A dispatched stage plans another key on its worker than the run that sent it."""


def run_single_stage(
    definition: str,
    stage: str,
    config_files: list[str] | None = None,
    overrides: list[str] | None = None,
    force: bool = False,
    upstream: Literal["reuse", "compute"] = "compute",
    expected_key: str | None = None,
) -> dict:
    """Run ``stage`` (and, unless ``upstream="reuse"``, its missing ancestors) of ``definition``.

    Args:
        expected_key: the key the trigger planned for ``stage`` (a dispatched stage, flows/dispatch.py): a plan
            here that gives another key (other code or config on this worker) stops before anything runs.
    """
    def check(the_plan: Plan, store: ArtifactStore) -> None:
        if stage not in the_plan:
            raise ValueError(f"stage {stage!r} is disabled in this configuration")
        if expected_key and (planned := the_plan.get(stage).key) != expected_key:
            raise StageKeyMismatchError(
                f"kept: stage {stage} plans key {planned[:12]} here, the run that sent it planned {expected_key[:12]}: "
                "this worker's code or config files differ (the same commit and config files on every worker)")
        if upstream == "reuse" and (missing := the_plan.missing_ancestors(store, stage)):
            raise MissingUpstreamError(f"stage {stage} needs {missing}, not in {store.root}; run with upstream=compute")

    return run_plan(definition, config_files or [], overrides or [], [stage] if force else [], stage,
                    command=f"stage {stage}", check=check)


@cache
def single_stage_flow(stage: str) -> Flow:
    """The flow that reruns one stage of KEPT, named ``kept-<stage>`` (``_`` written ``-``): made when first
    asked for, since a flow's parameter schema costs ~15 ms on 2 cores and `kept run --stage S` needs one."""
    if stage not in load_definition(KEPT_PIPELINE).graph.names:
        raise ValueError(f"unknown stage {stage!r}")

    def rerun_stage(
        config_files: list[str] | None = None,
        overrides: list[str] | None = None,
        force: bool = False,
        upstream: Literal["reuse", "compute"] = "compute",
    ) -> dict:
        return run_single_stage(KEPT_PIPELINE, stage, config_files, overrides, force, upstream)

    rerun_stage.__doc__ = f"Rerun the {stage} stage on its cached parents (computing missing ones unless upstream='reuse')."
    rerun_stage.__name__ = f"{stage}_flow"
    rerun_stage.__qualname__ = f"{stage}_flow"
    return kept_flow(rerun_stage, name=f"kept-{stage.replace('_', '-')}", log_prints=True, persist_result=False)

"""Flow-side machinery shared by every flow: plan once, run stage tasks, record and publish.

``PipelineRun.stage(spec, *parents, **roles)`` is the ``stage`` a pipeline's DAG function is called with: one call
per stage. It skips stages that the plan does not contain (disabled by an ablation switch, or beyond ``until``), forces the stages named in
``force``, prints one console line per stage (flows/console.py) and appends the outcome to the run
record and to Prefect artifacts (summary markdown per stage, a lineage table per run).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from prefect import Task, get_run_logger, tags
from prefect.artifacts import create_table_artifact
from prefect.context import get_run_context

from flows.console import report_stage
from tasks.stage_tasks import task_for
from kept_lib.engine.lineage import RunRecord, config_digest
from kept_lib.engine.context import StageSpec
from kept_lib.engine.dag import Plan, PipelineDefinition, Skipped, load_definition, plan
from kept_lib.engine.store import ArtifactRef, ArtifactStore

log = logging.getLogger("kept.flows")

@dataclass
class PipelineRun:
    """State of one flow run over a pipeline definition."""

    definition_ref: str
    definition: PipelineDefinition
    config: Any
    plan: Plan
    store: ArtifactStore
    force: set[str]
    record: RunRecord
    show_progress: bool = True
    publish: bool = True
    refs: dict[str, ArtifactRef] = field(default_factory=dict)

    @classmethod
    def start(
        cls,
        definition_ref: str,
        config_files: Sequence[str] = (),
        overrides: Sequence[str] = (),
        force: Sequence[str] = (),
        until: str | Sequence[str] | None = None,
        command: str = "",
    ) -> "PipelineRun":
        definition = load_definition(definition_ref)
        cfg = definition.load_config(config_files, overrides)
        the_plan = plan(definition.graph, cfg, until=until or None)
        unknown = set(force) - set(definition.graph.names)
        if unknown:
            raise ValueError(f"--force names unknown stage(s) {sorted(unknown)}; stages: {definition.graph.names}")
        store = ArtifactStore.for_config(cfg)
        record = RunRecord(store=store, command=command, config_digest=config_digest(cfg.model_dump(mode="json")),
                           config_files=[str(f) for f in config_files], overrides=list(overrides))
        try:
            record.flow_run_id = str(get_run_context().flow_run.id)  # type: ignore[union-attr]
        except Exception:
            pass
        record.save()
        if record.flow_run_id:
            _name_flow_run(record, the_plan.names)
        run_cfg = getattr(cfg, "run", None)
        return cls(
            definition_ref=definition_ref,
            definition=definition,
            config=cfg,
            plan=the_plan,
            store=store,
            force=set(force),
            record=record,
            show_progress=getattr(run_cfg, "show_progress", True),
            publish=getattr(run_cfg, "publish_prefect_artifacts", True),
        )

    def task_context(self) -> dict[str, Any]:
        """What every stage task receives (JSON-native, so Prefect can hash and log it)."""
        return {
            "definition": self.definition_ref,
            "config": self.config.model_dump(mode="json"),
            "store_root": str(self.store.root),
            "force": sorted(self.force),
            "show_progress": self.show_progress,
            "task_runner": getattr(getattr(self.config, "run", None), "task_runner", "sequential"),
            "publish": self.publish,  # each stage's Prefect artifacts are made in its task run (they hang on it)
        }

    def stage(self, spec: StageSpec, *parents: ArtifactRef | Skipped, **roles: ArtifactRef | Skipped) -> ArtifactRef | Skipped:
        """Run one stage (or skip it if the plan leaves it out); returns its artifact reference.

        This is the ``stage`` a pipeline's DAG function is called with (``definition.graph.dag(run.stage)``).
        The stage's task body reuses the stored artifact when its folder is whole (the store's manifest is
        the cache; Prefect keeps no cache of its own, see tasks/stage_tasks.py) and computes or repairs it
        otherwise.
        """
        planned = self.plan.get(spec.name)
        if planned is None:
            return Skipped(spec.name)
        parent_refs = [p for p in (*parents, *roles.values()) if isinstance(p, ArtifactRef)]
        started = time.perf_counter()
        state = self._run_task(task_for(spec.name), planned, parent_refs)
        ref = ArtifactRef.model_validate(state.result())
        seconds = time.perf_counter() - started
        self.refs[spec.name] = ref
        self.record.add(planned.name, planned.key, ref.status, seconds)
        get_run_logger().info("%-9s %s  %s in %.2f s", planned.name, planned.key[:12], ref.status, seconds)
        report_stage(planned.name, planned.key, ref.status, seconds)
        return ref

    def run_dag(self) -> None:
        """Run the pipeline's DAG function with this run's ``stage``: every planned stage, in DAG order.
        Every task run is tagged with the run's config digest (and, by its task, its stage's name)."""
        with tags(f"kept-config:{self.record.config_digest[:12]}"):
            self.definition.graph.dag(self.stage)

    def _run_task(self, task: Task, planned: Any, parent_refs: list[ArtifactRef]):
        """The task's final state. Sequential runs call it in this (the main) thread, so a SIGTERM or
        Ctrl-C reaches the stage at once, even while it waits on another process's store lock; a task
        in a worker thread would keep the process alive after the flow crashed. Dask runs submit it."""
        context = self.task_context()
        args = (planned, context, parent_refs)
        if context["task_runner"] == "dask":
            future = task.submit(*args)
            future.wait()
            return future.state
        return task(*args, return_state=True)

    @contextmanager
    def failing_marks_record(self) -> Iterator["PipelineRun"]:
        """Mark the run record failed if the flow body raises (the exception propagates)."""
        try:
            yield self
        except BaseException:
            self.finish("failed")
            raise

    def finish(self, status: str = "completed") -> dict[str, Any]:
        self.record.finish(status)
        if self.publish and self.record.stages:
            create_table_artifact(
                key="kept-lineage",
                table=[{**s, "key": s["key"][:16]} for s in self.record.stages],
                description=f"run {self.record.run_id}: what each stage computed or reused",
            )
        return {
            "run_id": self.record.run_id,
            "store_root": str(self.store.root),
            "stages": {n: r.model_dump() for n, r in self.refs.items()},
        }


def _name_flow_run(record: RunRecord, stages: Sequence[str]) -> None:
    """Name the Prefect flow run by the kept run id (``kept-<run id>``, what `kept runs` lists) instead of a
    random ``denim-otter``, and tag it with the config digest and the planned stages, so the UI tells runs apart."""
    from uuid import UUID

    from prefect.client.orchestration import get_client

    current = get_run_context().flow_run  # type: ignore[union-attr]
    wanted = {*current.tags, "kept", f"kept-config:{record.config_digest[:12]}", *(f"kept-stage:{s}" for s in stages)}
    try:
        with get_client(sync_client=True) as client:
            client.update_flow_run(UUID(record.flow_run_id), name=f"kept-{record.run_id}", tags=sorted(wanted))
    except Exception as e:  # a name is a convenience: never fail a run for it
        log.warning("kept: could not name the Prefect flow run %s: %s", record.flow_run_id, e)


def with_task_runner(flow_obj, cfg: Any):
    """The flow with the task runner the config asks for (``run.task_runner``: sequential or dask)."""
    run_cfg = getattr(cfg, "run", None)
    if getattr(run_cfg, "task_runner", "sequential") != "dask":
        return flow_obj
    from prefect_dask import DaskTaskRunner

    from kept_lib.engine.parallel import local_cluster_kwargs

    if run_cfg.dask_address:
        runner = DaskTaskRunner(address=run_cfg.dask_address)
    else:
        runner = DaskTaskRunner(cluster_kwargs=local_cluster_kwargs(run_cfg.dask_workers))
    return flow_obj.with_options(task_runner=runner)

"""The Prefect backend of the executor: each stage as its Prefect task run, inside the flow run that runs the plan.

``run_plan`` is what every flow calls (flows/pipeline.py, flows/single_stage.py): it plans once, and hands the
plan to the one executor, ``kept_lib.engine.execute.execute``, which walks the stages, passes each its force
flag, writes the run record and prints one console line per stage. With ``run.dispatch=deployments`` the
backend is flows/dispatch.py's ``DeploymentBackend`` (each stage on its deployment's work pool); otherwise
``PrefectBackend`` says how a stage runs here:

- as its stage task (tasks/stage_tasks.py), which reuses or computes it and publishes the stage's Prefect
  artifacts on its own task run; in the main thread (sequential), or submitted to the flow's Dask task runner;
- in a flow run named ``kept-<run id>`` (what `kept runs` lists), tagged ``kept``, ``kept-config:<digest>``
  and ``kept-stage:<stage>`` per planned stage; a task run is named by its stage, and carries the tags
  ``kept-stage:<stage>`` and ``kept-config:<digest>`` only where the server holds a tag concurrency limit
  (a global limit ``tag:<tag>``) for one of them: Prefect asks the server for a slot of every tag a task run
  carries, one round trip with a lease each (0.05-0.9 s on 2 cores), which a limit needs and nothing else does;
- with the run's lineage table (``kept-lineage``) published on the flow run once the record is closed.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable

from prefect import get_run_logger, tags
from prefect.artifacts import create_table_artifact
from prefect.context import get_run_context

from tasks.stage_tasks import task_for
from kept_lib.engine.dag import Plan, PlannedStage, load_definition, plan
from kept_lib.engine.execute import Backend, Outcome, execute, new_record, unknown_force
from kept_lib.engine.lineage import RunRecord
from kept_lib.engine.store import ArtifactRef, ArtifactStore

log = logging.getLogger("kept.flows")


@dataclass
class PrefectBackend:
    """How a stage runs in a Prefect flow run (see the module docstring)."""

    definition_ref: str
    config: Any
    store: ArtifactStore
    stages: Sequence[str]  # the planned stages, for the flow run's tags
    show_progress: bool = True
    publish: bool = True
    task_runner: str = "sequential"
    log: logging.Logger | logging.LoggerAdapter | None = None  # the flow run's logger (``get_run_logger``)
    digest: str = ""  # the run's config digest (12 hex), for the tags
    limited_tags: frozenset[str] | None = frozenset()  # tags with a concurrency limit; None: not known

    def task_context(self) -> dict[str, Any]:
        """What every stage task receives (JSON-native, so Prefect can hash and log it)."""
        return {
            "definition": self.definition_ref,
            "config": self.config.model_dump(mode="json"),
            "store_root": str(self.store.root),
            "show_progress": self.show_progress,
            "task_runner": self.task_runner,
            "publish": self.publish,  # each stage's Prefect artifacts are made in its task run (they hang on it)
        }

    @contextmanager
    def session(self, record: RunRecord | None) -> Iterator[None]:
        """Name and tag the flow run; learn which task-run tags a concurrency limit needs."""
        self.digest = record.config_digest[:12] if record is not None else ""
        if record is not None and record.flow_run_id:
            name_flow_run(record, self.stages)
        self.limited_tags = tag_concurrency_limits()
        yield

    def task_tags(self, stage: str) -> tuple[str, ...]:
        """The stage task's tags where a concurrency limit needs them (all of them when the limits are not known)."""
        wanted = (f"kept-stage:{stage}", f"kept-config:{self.digest}")
        if self.limited_tags is None or self.limited_tags.intersection(wanted):
            return wanted
        return ()

    def run_stage(self, stage: PlannedStage, force: bool, parents: Sequence[ArtifactRef]) -> Outcome:
        """The stage's task run. Sequential runs call it in this (the main) thread, so a SIGTERM or Ctrl-C
        reaches the stage at once, even while it waits on another process's store lock; a task in a worker
        thread would keep the process alive after the flow crashed. Dask runs submit it."""
        task = task_for(stage.name)
        args = (stage, self.task_context(), list(parents), force)
        with tags(*self.task_tags(stage.name)):
            if self.task_runner == "dask":
                future = task.submit(*args)
                future.wait()
                state = future.state
            else:
                state = task(*args, return_state=True)
        return Outcome(ArtifactRef.model_validate(state.result()).status)

    def finished(self, record: RunRecord | None) -> None:
        """The run's lineage table, on the flow run (completed or failed)."""
        if self.publish:
            publish_lineage(record)


def publish_lineage(record: RunRecord | None) -> None:
    """The run's lineage table (``kept-lineage``) on the current flow run, once its record is closed."""
    if record is not None and record.stages:
        create_table_artifact(
            key="kept-lineage",
            table=[{**s, "key": s["key"][:16]} for s in record.stages],
            description=f"run {record.run_id}: what each stage computed or reused",
        )


def run_plan(
    definition_ref: str,
    config_files: Sequence[str] = (),
    overrides: Sequence[str] = (),
    force: Sequence[str] = (),
    until: str | Sequence[str] | None = None,
    command: str = "",
    check: Callable[[Plan, ArtifactStore], None] | None = None,
) -> dict[str, Any]:
    """Plan the run and execute it stage by stage as task runs of the current flow run.

    Args:
        check: called with the plan and the store once the run record exists; what it raises fails the run
            (recorded ``failed``) before any stage runs (a single-stage flow's checks).

    Returns:
        the executor's result: ``run_id``, ``store_root``, ``stages`` (stage -> ArtifactRef dump).

    Raises:
        ValueError: ``force`` names an unknown stage.
    """
    definition = load_definition(definition_ref)
    cfg = definition.load_config(config_files, overrides)
    the_plan = plan(definition.graph, cfg, until=until or None)
    if problem := unknown_force(definition.graph.names, force):
        raise ValueError(problem)
    store = ArtifactStore.for_config(cfg)
    record = new_record(store, cfg, command, config_files, overrides)
    try:
        record.flow_run_id = str(get_run_context().flow_run.id)  # type: ignore[union-attr]
    except Exception:
        pass
    run_cfg = getattr(cfg, "run", None)
    backend: Backend
    if getattr(run_cfg, "dispatch", "local") == "deployments":  # each stage on its deployment's pool
        from flows.dispatch import DeploymentBackend, stage_deployments

        backend = DeploymentBackend(
            definition_ref=definition_ref,
            config_files=list(config_files),
            overrides=list(overrides),
            store=store,
            deployments=stage_deployments(definition.graph.names, run_cfg),
            stages=the_plan.names,
            publish=run_cfg.publish_prefect_artifacts,
            log=get_run_logger(),
        )
    else:
        backend = PrefectBackend(
            definition_ref=definition_ref,
            config=cfg,
            store=store,
            stages=the_plan.names,
            show_progress=getattr(run_cfg, "show_progress", True),
            publish=getattr(run_cfg, "publish_prefect_artifacts", True),
            task_runner=getattr(run_cfg, "task_runner", "sequential"),
            log=get_run_logger(),
        )
    if check is not None:
        try:
            check(the_plan, store)
        except BaseException:
            record.finish("failed")  # the run happened, and failed before its first stage
            raise
    return execute(the_plan, store, backend, record=record, force=set(force))


def name_flow_run(record: RunRecord, stages: Sequence[str]) -> None:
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


#: Global concurrency limits read per request while looking for tag limits.
LIMITS_PAGE = 200


def tag_concurrency_limits() -> frozenset[str] | None:
    """The tags the Prefect server holds a concurrency limit for (Prefect 3 keeps a tag limit as the global
    limit ``tag:<tag>``); None if the server could not say, so that no limit is bypassed by leaving tags off."""
    from prefect.client.orchestration import get_client

    found: set[str] = set()
    try:
        with get_client(sync_client=True) as client:
            for offset in range(0, 100 * LIMITS_PAGE, LIMITS_PAGE):
                page = client.read_global_concurrency_limits(limit=LIMITS_PAGE, offset=offset)
                found.update(limit.name.removeprefix("tag:") for limit in page if limit.name.startswith("tag:"))
                if len(page) < LIMITS_PAGE:
                    return frozenset(found)
    except Exception as e:  # tags on every task run then, as Prefect would have them
        log.warning("kept: could not read the Prefect server's concurrency limits: %s", e)
    return None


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

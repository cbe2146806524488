"""One Prefect task per stage. Each is thin: look up or compute the planned artifact, return a reference.

The store's manifests are the only cache. A task has no Prefect cache policy and persists no result
(``cache_policy=NO_CACHE``, ``persist_result=False``), so Prefect never reads a result record: a record
names its own serializer, and Prefect honours ``pickle``, so a record planted in a shared store could
run code (issue 20). The task body always runs; ``ArtifactStore.compute`` reuses the artifact when its
folder is whole and builds it otherwise (docs/contracts.md, "The cache").
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from prefect import Task, get_run_logger, task
from prefect.cache_policies import NO_CACHE

from tasks.publish import publish_stage
from kept_lib.pipeline import KEPT
from kept_lib.engine.dag import PlannedStage, load_definition, run_planned_stage
from kept_lib.engine.parallel import local_process_count
from kept_lib.engine.store import ArtifactRef, ArtifactStore


def _run_stage(stage: PlannedStage, run: dict[str, Any], parents: list[ArtifactRef] | None = None,
               force: bool = False) -> ArtifactRef:
    """Reuse or compute ``stage`` in the store named by ``run`` (a ``PrefectBackend.task_context()``); ``force``
    (the executor's decision) rebuilds it even if stored."""
    stage = PlannedStage.model_validate(stage)
    cfg = load_definition(run["definition"]).config_model.model_validate(run["config"])
    store = ArtifactStore(run["store_root"])
    expected = {p.stage: p.key for p in (ArtifactRef.model_validate(r) for r in parents or [])}
    mismatched = {n for n, k in expected.items() if stage.parents.get(n) != k}
    if mismatched:
        raise RuntimeError(f"stage {stage.name}: parent refs {sorted(mismatched)} do not match the plan")
    with _parallel_map(run) as parallel_map:
        view, status = run_planned_stage(
            store,
            stage,
            cfg,
            force=force,
            show_progress=run.get("show_progress", True),
            log=get_run_logger(),
            parallel_map=parallel_map,
            # counted here, on the machine that runs the stage (a Dask or Prefect worker may be another one)
            processes=local_process_count(getattr(getattr(cfg, "run", None), "local_processes", None),
                                          run.get("task_runner", "sequential")),
        )
    if run.get("publish", True):
        publish_stage(view, status)
    return ArtifactRef(stage=view.stage, key=view.key, status=status)


@contextmanager
def _parallel_map(run: dict[str, Any]) -> Iterator[Any]:
    """The shard map of ``StageContext.map``: None (sequential) unless ``run.task_runner=dask``.

    On a Dask worker of the flow's ``DaskTaskRunner`` (``kept run``, ``flows.runner.with_task_runner``)
    the shards go to that cluster (``DaskMap``). A task that is not on a Dask worker - a flow started by a
    Prefect worker from a deployment, whose task runner is the flow's default - gets a client of its own
    (``ClientMap``): to ``run.dask_address``, or to a temporary local cluster for this stage.
    """
    if run.get("task_runner") != "dask":
        yield None
        return
    from distributed import get_worker

    try:
        get_worker()
    except ValueError:  # not on a Dask worker
        run_cfg = run.get("config", {}).get("run", {})
        with ClientMap(run_cfg.get("dask_address"), int(run_cfg.get("dask_workers") or 2)) as own:
            yield own
        return
    yield DaskMap()


class DaskMap:
    """``StageContext.map`` on the Dask cluster this task runs on (``run.task_runner=dask``).

    ``parallelism`` (the cluster's worker threads) tells a stage how many shards to cut. While the shards
    run, the waiting stage task secedes from its worker's thread pool, so its own worker computes shards
    too (prefect-dask's client does not do that by itself). Results come back in item order.
    """

    def __init__(self) -> None:
        self._parallelism: int | None = None

    @property
    def parallelism(self) -> int:
        if self._parallelism is None:
            from prefect_dask import get_dask_client

            with get_dask_client() as client:
                self._parallelism = max(1, sum(client.nthreads().values()))
        return self._parallelism

    def __call__(self, fn, items):
        from distributed import rejoin, secede
        from prefect_dask import get_dask_client

        with get_dask_client() as client:
            futures = client.map(fn, list(items), pure=False)
            try:
                secede()
            except ValueError:  # not on a Dask worker thread (e.g. a local test): nothing to free
                return client.gather(futures)
            try:
                return client.gather(futures)
            finally:
                rejoin()


class ClientMap(DaskMap):
    """``StageContext.map`` through a Dask client this task opens itself, lazily (a stage that never maps
    starts no cluster): to ``address``, or to a temporary ``LocalCluster`` of ``n_workers`` processes,
    closed when the stage ends. The task itself is not a Dask worker, so there is nothing to secede."""

    def __init__(self, address: str | None, n_workers: int) -> None:
        super().__init__()
        self.address = address
        self.n_workers = n_workers
        self._client: Any = None
        self._cluster: Any = None

    def __enter__(self) -> ClientMap:
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._client is not None:
            self._client.close()
        if self._cluster is not None:
            self._cluster.close()

    @property
    def client(self) -> Any:
        if self._client is None:
            from distributed import Client, LocalCluster

            from kept_lib.engine.parallel import local_cluster_kwargs

            if self.address:
                get_run_logger().info("stage shards go to the Dask scheduler at %s", self.address)
                self._client = Client(self.address)
            else:
                get_run_logger().info("stage shards go to a temporary local Dask cluster of %d workers", self.n_workers)
                self._cluster = LocalCluster(**local_cluster_kwargs(self.n_workers))
                self._client = Client(self._cluster)
        return self._client

    @property
    def parallelism(self) -> int:
        if self._parallelism is None:
            self._parallelism = max(1, sum(self.client.nthreads().values()))
        return self._parallelism

    def __call__(self, fn, items):
        return self.client.gather(self.client.map(fn, list(items), pure=False))


def stage_task(name: str) -> Task:
    """The Prefect task for one stage (same body for every stage; the plan says what it computes).

    No cache policy and no persisted result: Prefect reads nothing from disk for it (the returned
    ``ArtifactRef`` stays in memory, where the flow reads it). No tags of its own: the run adds them where a
    concurrency limit needs them (flows/runner.py, ``PrefectBackend.task_tags``).
    """
    return task(
        _run_stage,
        name=name,
        task_run_name=f"{name}",
        cache_policy=NO_CACHE,
        persist_result=False,
        cache_result_in_memory=True,
    )


# One task per stage of KEPT, derived from its DAG (a custom pipeline's stages get theirs in task_for).
TASKS: dict[str, Task] = {name: stage_task(name) for name in KEPT.graph.names}


def task_for(name: str) -> Task:
    """The task of a KEPT stage, or one made (once) for a stage of a custom pipeline."""
    if name not in TASKS:
        TASKS[name] = stage_task(name)
    return TASKS[name]

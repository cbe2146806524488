"""Stages sent to the work pool that fits them: the executor's backend for ``run.dispatch=deployments``, and
the checks a dispatched stage makes on its worker before it starts.

    prefect deployment run kept-pipeline/pipeline                  # prefect.yaml: dispatch=deployments
    kept run run.dispatch=deployments                              # the same from a laptop, PREFECT_API_URL set

The trigger (the flow run that runs the plan, on any machine that sees the store) walks the plan with the one
executor (kept_lib/engine/execute.py: force, the run record, the console lines). ``DeploymentBackend`` runs
each stage that is not already whole in the store as a flow run of the deployment ``run.stage_deployments``
names for it (``run.default_deployment`` otherwise): by default ``kept-stage/stage-gpu`` (the ``kept-gpu``
pool) for the training, embedding and generation stages, ``kept-stage/stage`` (``kept-process``) for the
others. Each is Prefect's ``run_deployment``, linked as a subflow (the UI shows the tree), with
``upstream=reuse``: the parents are already in the store, and the worker computes only its stage.

The shared store is the hand-over; no result travels through Prefect. The trigger sends its store's root and
id (kept_lib/engine/store_identity.py) and the stage's planned key; the worker (``store_for_this_run``, called
by flows/stage_flow.py) uses ``$KEPT_ARTIFACTS`` or else that root, and refuses to start if that store has
another id, or none; the stage refuses if it plans another key (other code or config on the worker). Once
the flow run has completed, the trigger checks that its own store holds the artifact under the planned key,
and reads what the stage did (computed, reused, ...) from the run record the worker wrote into the store.
"""

from __future__ import annotations

import json
import logging
import os
import re
import socket
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from prefect import tags
from prefect.deployments import run_deployment

from kept_lib.engine.dag import PlannedStage, load_definition
from kept_lib.engine.execute import Outcome
from kept_lib.engine.lineage import RUNS_DIR, RunRecord, read_run, run_stages
from kept_lib.engine.store import STORE_ENV, ArtifactRef, ArtifactStore, configured_root
from kept_lib.engine.store_identity import ensure_store_id, store_mismatch

POLL_S = 2  # how often the trigger asks the API whether a stage's flow run has finished (run_deployment's poll)
_RUN_NAME = re.compile(r"kept-(\d{8}T\d{6}-[0-9a-f]{6})")  # flows.runner.name_flow_run: kept-<run id>


class DispatchError(RuntimeError):
    """A dispatched stage did not end with its artifact in the trigger's store."""


class WorkerStoreError(ValueError):
    """A dispatched flow run's worker does not see the store the trigger named."""


# ------------------------------------------------------------------------------------------ the trigger


def stage_deployments(names: Sequence[str], run_cfg: Any) -> dict[str, str]:
    """stage -> the deployment that runs it, for every stage of ``names`` (``run.stage_deployments``, else
    ``run.default_deployment``).

    Raises:
        ValueError: the map names a stage the pipeline lacks, or a deployment is not ``flow/deployment``.
    """
    mapping = dict(run_cfg.stage_deployments)
    if unknown := sorted(set(mapping) - set(names)):
        raise ValueError(f"run.stage_deployments names {', '.join(unknown)}, not stages of this pipeline "
                         f"(stages: {', '.join(names)}); set run.stage_deployments for it "
                         "({} sends every stage to run.default_deployment)")
    chosen = {n: mapping.get(n, run_cfg.default_deployment) for n in names}
    for stage, name in chosen.items():
        if name.count("/") != 1 or not all(name.split("/")):
            where = f"run.stage_deployments.{stage}" if stage in mapping else "run.default_deployment"
            raise ValueError(f"{where}: {name!r} is not a deployment name (flow/deployment, e.g. kept-stage/stage)")
    return chosen


def deployment_pools(names: set[str]) -> dict[str, str]:
    """deployment -> its work pool, read from the Prefect API; every deployment must exist before a stage runs.

    Raises:
        DispatchError: a deployment the run needs is not on the server (one line naming it and the server).
    """
    from prefect.client.orchestration import get_client
    from prefect.exceptions import ObjectNotFound
    from prefect.settings import PREFECT_API_URL

    pools = {}
    with get_client(sync_client=True) as client:
        for name in sorted(names):
            try:
                pools[name] = client.read_deployment_by_name(name).work_pool_name or "(no work pool)"
            except ObjectNotFound:
                raise DispatchError(
                    f"deployment {name} (run.stage_deployments / run.default_deployment) is not on the Prefect server "
                    f"at {PREFECT_API_URL.value() or '(a temporary one: workers cannot reach it)'}: deploy it there "
                    "(`prefect --no-prompt deploy --all` from a checkout) and start a worker for its pool") from None
    return pools


@dataclass
class DeploymentBackend:
    """Each stage as a flow run of its deployment, on that deployment's work pool (see the module docstring)."""

    definition_ref: str
    config_files: Sequence[str]
    overrides: Sequence[str]
    store: ArtifactStore
    deployments: Mapping[str, str]  # stage -> flow/deployment (``stage_deployments``)
    stages: Sequence[str]  # the planned stages, for the flow run's name and tags
    publish: bool = True
    log: logging.Logger | logging.LoggerAdapter | None = None
    store_id: str = ""  # the store's id, read (or written, once) when the run starts
    pools: dict[str, str] = field(default_factory=dict)  # deployment -> work pool, read when the run starts

    @contextmanager
    def session(self, record: RunRecord | None) -> Iterator[None]:
        """Before any stage: the store's id, every deployment's pool (a missing one stops the run here), the
        flow run's name and tags (as ``PrefectBackend``)."""
        from flows.runner import name_flow_run

        self.store_id = ensure_store_id(self.store.root)
        self.pools = deployment_pools({self.deployments[s] for s in self.stages})
        if record is not None and record.flow_run_id:
            name_flow_run(record, self.stages)
        with tags(f"kept-config:{record.config_digest[:12] if record is not None else ''}"):
            yield

    def run_stage(self, stage: PlannedStage, force: bool, parents: Sequence[ArtifactRef]) -> Outcome:
        """Reuse the stage if it is whole here; else run it on its pool and check the store holds it after."""
        if not force and self.store.check(stage.name, stage.key) is None:
            return Outcome("reused")  # nothing to send: no flow run, no worker start-up
        deployment = self.deployments[stage.name]
        where = f"{deployment} (work pool {self.pools.get(deployment, '?')})"
        if self.log is not None:
            self.log.info("%s %s -> %s", stage.name, stage.key[:12], where)
        flow_run = run_deployment(
            deployment,
            parameters={"stage": stage.name, "config_files": list(self.config_files), "overrides": list(self.overrides),
                        "force": force, "upstream": "reuse", "pipeline": self.definition_ref,
                        "store": str(self.store.root), "store_id": self.store_id, "key": stage.key},
            tags=["kept", f"kept-stage:{stage.name}"],
            timeout=None,  # training takes hours; a run nobody picks up waits (Late in the UI) for a worker
            poll_interval=POLL_S,
            as_subflow=True,
        )
        state = flow_run.state
        if state is None or not state.is_completed():
            message = " ".join(str(getattr(state, "message", "") or "").split())[:300]
            raise DispatchError(f"stage {stage.name}: flow run {flow_run.name} on {where} ended "
                                f"{getattr(state, 'name', 'without a state')}" + (f": {message}" if message else ""))
        if (damage := self.store.check(stage.name, stage.key)) is not None:
            raise DispatchError(f"stage {stage.name}: flow run {flow_run.name} on {where} completed, but {self.store.root} "
                                f"does not hold {stage.name}/{stage.key[:12]} ({damage.reason}): its worker wrote "
                                "another store")
        return Outcome(_recorded_status(self.store, flow_run, stage.name) or ("forced" if force else "computed"))

    def finished(self, record: RunRecord | None) -> None:
        if self.publish:
            from flows.runner import publish_lineage

            publish_lineage(record)


def _recorded_status(store: ArtifactStore, flow_run: Any, stage: str) -> str | None:
    """What the stage's flow run did with it (computed, reused, forced, repaired), from the run record it wrote
    into the store: the flow run is named ``kept-<run id>`` (flows.runner) and the record names the flow run."""
    match = _RUN_NAME.fullmatch(flow_run.name or "")
    run = read_run(store.root / RUNS_DIR / f"{match[1]}.json") if match else None
    if run is None or run.get("flow_run_id") != str(flow_run.id):
        return None
    status = next((s.get("status") for s in run_stages(run) if s["stage"] == stage), None)
    return status if isinstance(status, str) else None


# ------------------------------------------------------------------------------------------ the worker


def in_deployment_run() -> bool:
    """Whether this flow run was started from a deployment (by a worker), not called in-process (read from the
    run's context: ``prefect.runtime.deployment.id`` would ask the API when the run has no deployment)."""
    from prefect.context import FlowRunContext

    context = FlowRunContext.get()
    return bool(context and context.flow_run and context.flow_run.deployment_id)


def store_for_this_run(pipeline: str, config_files: Sequence[str], overrides: Sequence[str], store: str | None,
                       store_id: str | None) -> str | None:
    """The store root this flow run must use (None: kept's usual choice, ``store.root`` / ``$KEPT_ARTIFACTS``).

    - ``store_id`` given (a dispatched stage): ``$KEPT_ARTIFACTS`` on this worker (its mount of the shared
      store), else the trigger's ``store``; that store must hold ``store_id``.
    - ``store`` alone (``--param store=DIR``): that folder.
    - neither, in a deployment run: ``$KEPT_ARTIFACTS`` or the config's ``store.root`` must name one; a worker's
      own ``./artifacts`` (its checkout's) is never filled silently.

    Raises:
        WorkerStoreError: one line naming the store and why it is not the one meant.
    """
    worker_root = os.environ.get(STORE_ENV)
    if store_id:
        root = worker_root or store
        if not root:
            raise WorkerStoreError(f"kept: on worker {socket.gethostname()}, this run names store id {store_id[:12]} "
                                   f"but no store root: set {STORE_ENV} to the shared store")
        named = f"${STORE_ENV} on worker {socket.gethostname()}" if worker_root else "the root the trigger sent"
        root = str(ArtifactStore(root).root)
        if problem := store_mismatch(root, store_id, named):
            raise WorkerStoreError(f"kept: {problem}")
        return root
    if store:
        return str(ArtifactStore(store).root)
    if worker_root or not in_deployment_run():
        return None
    if configured_root(load_definition(pipeline).load_config(list(config_files), list(overrides))):
        return None
    raise WorkerStoreError(f"kept: this deployment run names no artifact store and {STORE_ENV} is not set on worker "
                           f"{socket.gethostname()}: set it there (the shared store) or pass --param store=DIR; a "
                           "worker's own ./artifacts is never used")


def store_override(root: str) -> str:
    """The ``store.root=`` override for ``root`` (quoted, so a path with ``: `` or ``#`` stays one string)."""
    return f"store.root={json.dumps(root)}"

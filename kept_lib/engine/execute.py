"""The one executor of every run: walk a plan's stages in order, pass each its force flag, keep the run record,
print one console line per stage. A backend says only how one stage is run.

    the_plan = plan(definition.graph, cfg)
    store = ArtifactStore.for_config(cfg)
    record = new_record(store, cfg, "kept-pipeline", config_files, overrides)
    result = execute(the_plan, store, LocalBackend(store, cfg), record=record, force={"kb"})

Backends (each a few lines; none is a subclass of another):

- ``LocalBackend`` (here): the stage in this process (``run_planned_stage``); no Prefect.
- ``PrefectBackend`` (flows/runner.py): the stage as its Prefect task run (tasks/stage_tasks.py), in a flow run
  named ``kept-<run id>`` with the config's tags; its artifacts hang on the task run.
- ``TorchrunBackend`` (flows/finetune_launch.py): the stage on every rank of a torchrun launch.
- ``DeploymentBackend`` (flows/dispatch.py): the stage as a flow run of a Prefect deployment, on the work pool
  that fits it (``run.dispatch=deployments``), the shared store as the hand-over.

What the engine owns, for all four:

- the walk: ``the_plan.stages`` in DAG order; a stage the plan leaves out (switched off, beyond ``until``) is
  skipped because it is not there;
- force: stage ``s`` is rebuilt when ``s in force`` (``unknown_force`` refuses a name that is no stage); reuse:
  the store decides (``ArtifactStore.compute`` reuses a whole folder), and ``stored_plan`` tells a caller
  that every planned stage is whole, so nothing needs a backend that can compute;
- the run record (``_runs/<run id>.json`` and ``latest.json``): written when the run starts, after every stage
  (so a crash or a kill keeps what finished), and at the end, ``completed`` or ``failed``;
- the console: one ``stage_line`` per stage on stderr (``stage_lines_off`` within an ablation), and one log line
  per stage on the backend's logger.

This module is not in any stage's code version (no stage imports it): editing it moves no key.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Collection, Iterator, Mapping, Sequence
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from typing import Any, Protocol

from pydantic import BaseModel

from kept_lib.engine.dag import Plan, PlannedStage, run_planned_stage
from kept_lib.engine.lineage import RunRecord, config_digest
from kept_lib.engine.store import ArtifactRef, ArtifactStore

# Widest stage name of KEPT's graph ("baselines"); longer names only shift their own line.
STAGE_WIDTH = 9


# ------------------------------------------------------------------------------------------ the console


@dataclass
class ConsoleSettings:
    """``stage_lines``: print a line as each stage finishes (an ablation prints one line per variant instead)."""

    stage_lines: bool = True


SETTINGS = ConsoleSettings()


@contextmanager
def stage_lines_off() -> Iterator[None]:
    """Within: stages print no line of their own (the caller reports them together)."""
    before = SETTINGS.stage_lines
    SETTINGS.stage_lines = False
    try:
        yield
    finally:
        SETTINGS.stage_lines = before


def say(text: str) -> None:
    """One line of progress on stderr (stdout stays for results, so `kept run | tail -1` is the result path).

    Written to the stream, not print()ed: a flow's ``log_prints`` would turn a print into a Prefect log line.
    """
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


def stage_line(stage: str, key: str, status: str, seconds: float) -> str:
    return f"  {stage:<{STAGE_WIDTH}}  {key[:12]}  {status:<8}  {seconds:6.2f} s"


def report_stage(stage: str, key: str, status: str, seconds: float) -> None:
    if SETTINGS.stage_lines:
        say(stage_line(stage, key, status, seconds))


# ------------------------------------------------------------------------------------------ backends


@dataclass(frozen=True)
class Outcome:
    """What a backend did with one stage: the store's status (``computed``, ``reused``, ``forced``,
    ``repaired``; a torchrun rank's ``joined`` / ``rank0``) and, where the backend measured the stage's
    time before the engine asked (a check made before the run), that time; else the engine's clock counts."""

    status: str
    seconds: float | None = None


class Backend(Protocol):
    """How one stage runs. The engine calls ``session`` once around the whole walk, ``run_stage`` once per
    planned stage in order, and ``finished`` once the record is closed (either way)."""

    log: logging.Logger | logging.LoggerAdapter | None  # where the engine logs each stage's outcome (None: nowhere)

    def session(self, record: RunRecord | None) -> AbstractContextManager[Any]:
        """Around the walk (a Prefect flow run's name and tags); ``record`` is already written once."""
        ...

    def run_stage(self, stage: PlannedStage, force: bool, parents: Sequence[ArtifactRef]) -> Outcome:
        """Reuse or compute ``stage`` (its parents are committed: ``parents`` are their refs in this run)."""
        ...

    def finished(self, record: RunRecord | None) -> None:
        """After the record is closed (``completed`` or ``failed``): publish what the backend publishes."""
        ...


@dataclass
class LocalBackend:
    """Every stage in this process, by ``run_planned_stage``: no Prefect, no other process.

    ``stored``: stages the caller has just found whole (``stored_plan``: stage -> seconds the check took),
    reused without a second check unless forced.
    """

    store: Any  # an ArtifactStore, or one composed around it (a torchrun rank's)
    cfg: BaseModel
    show_progress: bool = True
    log: logging.Logger | None = None
    stored: Mapping[str, float] = field(default_factory=dict)

    def session(self, record: RunRecord | None) -> AbstractContextManager[Any]:
        return _nothing()

    def run_stage(self, stage: PlannedStage, force: bool, parents: Sequence[ArtifactRef]) -> Outcome:
        if not force and stage.name in self.stored:
            return Outcome("reused", self.stored[stage.name])
        _, status = run_planned_stage(self.store, stage, self.cfg, force=force, show_progress=self.show_progress,
                                      log=logging.getLogger(f"kept.{stage.name}"))
        return Outcome(status)

    def finished(self, record: RunRecord | None) -> None:
        return None


@contextmanager
def _nothing() -> Iterator[None]:
    yield


# ------------------------------------------------------------------------------------------ decisions


def unknown_force(names: Sequence[str], force: Collection[str]) -> str:
    """The message for ``force`` naming a stage that ``names`` lacks, or "" when every name is a stage."""
    unknown = sorted(set(force) - set(names))
    if not unknown:
        return ""
    return f"--force names unknown stage(s) {', '.join(unknown)}; stages: {', '.join(names)}"


def stored_plan(the_plan: Plan, store: ArtifactStore, force: Collection[str] = ()) -> dict[str, float] | None:
    """stage -> seconds its check took, if nothing is forced and every planned stage is whole in ``store``
    (``ArtifactStore.check``, the test a stage makes before it reuses its artifact); else None (stops at the
    first stage that is not: something to compute or repair)."""
    if force or not the_plan.stages:
        return None
    checked: dict[str, float] = {}
    for planned in the_plan.stages:
        started = time.perf_counter()
        if store.check(planned.name, planned.key) is not None:
            return None
        checked[planned.name] = time.perf_counter() - started
    return checked


# ------------------------------------------------------------------------------------------ the run


def new_record(store: ArtifactStore, cfg: BaseModel, command: str, config_files: Sequence[str] = (),
               overrides: Sequence[str] = ()) -> RunRecord:
    """The record of a run of ``cfg`` (not written yet: ``execute`` writes it)."""
    return RunRecord(store=store, command=command, config_digest=config_digest(cfg.model_dump(mode="json")),
                     config_files=[str(f) for f in config_files], overrides=list(overrides))


def execute(the_plan: Plan, store: ArtifactStore, backend: Backend, *, record: RunRecord | None,
            force: Collection[str] = (), save_each_stage: bool = True) -> dict[str, Any]:
    """Run every stage of ``the_plan``, in order, through ``backend``; record and print each one.

    Args:
        record: the run's record (``new_record``), or None for a process that keeps none (a torchrun rank
            other than 0).
        force: stages to rebuild even if stored.
        save_each_stage: write the record after each stage (so a kill keeps it); False writes it once, at the
            end: for a run that computes nothing (``stored_plan``), which nothing can interrupt half-way.

    Returns:
        ``run_id`` (None without a record), ``store_root`` and ``stages``: stage -> ArtifactRef dump, in order
        (what the flows return and `kept run` prints).

    Raises:
        whatever a stage raises, after the record is marked ``failed``.
    """
    refs: dict[str, ArtifactRef] = {}
    if record is not None and save_each_stage:
        record.save()
    try:
        with backend.session(record):
            for planned in the_plan.stages:
                started = time.perf_counter()
                outcome = backend.run_stage(planned, planned.name in force, [refs[p] for p in planned.parents])
                seconds = time.perf_counter() - started if outcome.seconds is None else outcome.seconds
                refs[planned.name] = ArtifactRef(stage=planned.name, key=planned.key, status=outcome.status)
                if record is not None:
                    record.add(planned.name, planned.key, outcome.status, seconds, save=save_each_stage)
                if backend.log is not None:
                    backend.log.info("%-9s %s  %s in %.2f s", planned.name, planned.key[:12], outcome.status, seconds)
                report_stage(planned.name, planned.key, outcome.status, seconds)
    except BaseException:
        _close(record, backend, "failed")
        raise
    _close(record, backend, "completed")
    return {
        "run_id": record.run_id if record is not None else None,
        "store_root": str(store.root),
        "stages": {name: ref.model_dump() for name, ref in refs.items()},
    }


def _close(record: RunRecord | None, backend: Backend, status: str) -> None:
    if record is not None:
        record.finish(status)
    backend.finished(record)


__all__ = ["Backend", "LocalBackend", "Outcome", "SETTINGS", "execute", "new_record", "report_stage", "say",
           "stage_line", "stage_lines_off", "stored_plan", "unknown_force"]

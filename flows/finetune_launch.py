"""Data-parallel fine-tuning: the entry point to run under ``torchrun`` or ``accelerate launch``.

    torchrun --nproc_per_node 4 -m flows.finetune_launch --stage stage_c [--config FILE ...] [key=value ...]
    accelerate launch --num_processes 4 -m flows.finetune_launch --stage stage_c
    torchrun --nproc_per_node 2 -m flows.finetune_launch --stage stage_b vlm.device=cpu    # CPU: gloo
    python -m flows.finetune_launch --stage stage_c                                        # one process

``--stage NAME`` runs NAME and every stage it needs, like ``kept run --stage NAME`` (stored ones are
reused; ``--force NAME`` recomputes one; ``--upstream reuse`` refuses to compute any ancestor).

Why not ``torchrun -m flows.cli run``: every rank would start its own Prefect run and ask the artifact
store for the same key. The store's per-key lock lets rank 0 build while the other ranks wait, so rank 0
blocks in DDP's first collective, and the other ranks -- once the lock frees -- reuse the artifact: a
deadlock, or at best one GPU training. (``kept run`` therefore refuses to start under a launcher.) Here:

1. every rank loads the same config and plans the same keys (``kept_lib.engine.dag.plan``);
2. a stage that is not a fine-tuning stage (dataset, clips, encoder, kb, retrieve, backbone, ...) is
   reused, or built by rank 0 alone while the other ranks wait on a barrier;
3. a fine-tuning stage (``stage_a`` / ``stage_b`` / ``stage_c``) is built by all ranks together, and
   trains exactly what one process trains with the same config (each rank accumulates ``grad_accum / W``
   micro-batches per step; see ``kept_lib.finetune.train``), so its key holds no world size. Rank 0
   asks the store for the artifact; only when the store is about to build it (under the key's lock) does
   rank 0 tell the other ranks to join -- if it is already whole they reuse it. The other ranks run the
   same stage function on the same parents, with a private output folder that must stay empty (only
   rank 0 writes; checked) and the store's checkpoint folder of the key (rank 0 picks the checkpoint to
   resume from, every rank loads it), then wait for rank 0 to commit the artifact;
4. after every stage the ranks meet on a barrier, so the next stage reads a committed artifact.

Every rank walks the plan through the one executor (``kept_lib.engine.execute``, as `kept run` does), with
``TorchrunBackend`` saying how a stage runs on that rank; rank 0 keeps the run record.

Before any stage runs, the launch checks that the world size divides ``grad_accum`` of each fine-tuning
stage it would train (those not whole in the store, or forced; rank 0 looks, every rank learns the answer);
otherwise every rank fails with ``LaunchError`` (exit status 2) naming the field, its value, the world size
and the fix -- before rank 0 builds anything upstream.

Waiting for rank 0 (a long upstream stage, another process holding the key's lock) uses a gloo group
with its own timeout (``--wait-timeout-min``, default a day); the training collectives time out after
``--timeout-min`` (default 30). The artifact store must be on a filesystem every rank sees. The run is
recorded in the store's run records (``kept artifacts``, ``kept lineage``), not in Prefect.

Every rank uses the one ``ArtifactStore`` through its own contract: rank 0's announcement and the other
ranks' joining are composed around it (``_AnnouncingStore``, ``_JoiningStore``: ``compute`` with the base
signature and return value, every other attribute the store's own), not subclasses of it.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

from kept_lib.engine.dag import PlannedStage, load_definition, plan, run_planned_stage
from kept_lib.engine.stage_api import ArtifactView
from kept_lib.engine.execute import LocalBackend, Outcome, execute, new_record, stage_lines_off, unknown_force
from kept_lib.engine.numerics import apply_numerics
from kept_lib.engine.store import ArtifactStore
from kept_lib import KEPT_PIPELINE

#: Stages whose entry lives here are trained by every rank; all others are built by rank 0 alone.
DATA_PARALLEL_MODULE = "kept_lib.finetune.stage"

_REUSE, _BUILD = 0, 1
log = logging.getLogger("kept.launch")


class LaunchError(ValueError):
    """The launch cannot start: unknown or disabled stage, bad ``--force``, an inconsistent DAG."""


def is_data_parallel(stage: PlannedStage) -> bool:
    """Whether every rank takes part in building ``stage`` (the LoRA fine-tuning stages)."""
    return stage.entry.partition(":")[0] == DATA_PARALLEL_MODULE


class _AnnouncingStore:
    """Rank 0's store: ``store`` itself, except that ``compute`` calls ``announce()`` right before it builds an
    artifact (under the key's lock), so the other ranks join a build only when one happens.

    Args:
        store: the launch's artifact store.
        announce: tells the other ranks that rank 0 builds (``_BUILD``).
    """

    def __init__(self, store: ArtifactStore, announce: Callable[[], None]):
        self.store = store
        self._announce = announce
        self.announced = False

    def __getattr__(self, name: str) -> Any:  # reads (get, view, check, root, ...) are the store's
        return getattr(self.store, name)

    def compute(self, stage: str, key: str, build: Callable[[Path, Path], dict[str, Any]],
                manifest_fields: dict[str, Any], force: bool = False) -> tuple[ArtifactView, str]:
        """``ArtifactStore.compute``, announcing the build first."""

        def announced_build(out_dir: Path, checkpoint_dir: Path) -> dict[str, Any]:
            self.announced = True
            self._announce()
            return build(out_dir, checkpoint_dir)

        return self.store.compute(stage, key, announced_build, manifest_fields, force=force)


class _JoiningStore:
    """A non-zero rank's store while rank 0 builds an artifact: ``compute`` runs the build with rank 0 and
    returns rank 0's committed artifact (status ``"joined"``); it locks and writes nothing.

    The build runs in an empty scratch folder that must stay empty (only rank 0 writes an artifact's files)
    with the store's checkpoint folder of the key (rank 0 picks the checkpoint to resume from); then the
    rank waits for rank 0 to commit.

    Args:
        store: the launch's artifact store (read only).
        rank: this rank, for messages.
        wait_for_commit: returns once rank 0 has committed the artifact it built.
    """

    def __init__(self, store: ArtifactStore, rank: int, wait_for_commit: Callable[[], None]):
        self.store = store
        self._rank = rank
        self._wait_for_commit = wait_for_commit

    def __getattr__(self, name: str) -> Any:  # reads (get, view, check, root, ...) are the store's
        return getattr(self.store, name)

    def compute(self, stage: str, key: str, build: Callable[[Path, Path], dict[str, Any]],
                manifest_fields: dict[str, Any], force: bool = False) -> tuple[ArtifactView, str]:
        """Train with rank 0 (``manifest_fields`` and ``force`` are rank 0's to use), then return its artifact."""
        with tempfile.TemporaryDirectory(prefix=f"kept-{stage}-rank{self._rank}-") as scratch:
            build(Path(scratch), self.store.checkpoint_dir(stage, key))
            written = sorted(str(p.relative_to(scratch)) for p in Path(scratch).rglob("*"))
        if written:
            raise RuntimeError(f"rank {self._rank} wrote {written[:5]} while building {stage}/{key[:12]}; "
                               "only rank 0 may write an artifact's files")
        self._wait_for_commit()
        return self.store.view(stage, key), "joined"


class _Ranks:
    """The process group of this launch (``world == 1``: no group, every call is local)."""

    def __init__(self, cpu: bool, timeout_min: float, wait_timeout_min: float):
        from accelerate import PartialState

        self.state = PartialState(cpu=cpu, timeout=timedelta(minutes=timeout_min))
        self.rank, self.world = self.state.process_index, self.state.num_processes
        self._wait_group = None
        if self.world > 1:
            import torch.distributed as dist

            self._wait_group = dist.new_group(backend="gloo", timeout=timedelta(minutes=wait_timeout_min))

    def broadcast_int(self, value: int) -> int:
        """Rank 0's ``value`` on every rank (over the long-timeout group: it may wait for rank 0's work)."""
        if self.world == 1:
            return value
        import torch
        import torch.distributed as dist

        t = torch.tensor([value], dtype=torch.int64)
        dist.broadcast(t, src=0, group=self._wait_group)
        return int(t[0])

    def barrier(self) -> None:
        if self.world > 1:
            import torch.distributed as dist

            dist.barrier(group=self._wait_group)


def _training_device_is_cpu(cfg: Any) -> bool:
    vlm = getattr(cfg, "vlm", None)
    if vlm is not None:
        from kept_lib.vlm.backbone import select_device

        return select_device(vlm.device)[0].type == "cpu"
    import torch

    return not torch.cuda.is_available()


@dataclass
class TorchrunBackend:
    """A stage on one rank of a launch: a fine-tuning stage by every rank together (``_data_parallel_stage``),
    any other by rank 0 alone (``LocalBackend``; the other ranks report ``rank0``); then a barrier of all ranks."""

    ranks: _Ranks
    store: ArtifactStore
    cfg: Any
    show_progress: bool
    log: logging.Logger | None = None

    def session(self, record: Any) -> AbstractContextManager[Any]:
        return nullcontext()

    def run_stage(self, stage: PlannedStage, force: bool, parents: Sequence[Any]) -> Outcome:
        if is_data_parallel(stage) and self.ranks.world > 1:
            status = _data_parallel_stage(self.ranks, self.store, stage, self.cfg, force, self.show_progress)
        elif self.ranks.rank == 0:
            status = LocalBackend(self.store, self.cfg, show_progress=self.show_progress).run_stage(stage, force, parents).status
        else:
            status = "rank0"
        self.ranks.barrier()  # rank 0 has committed the stage: the next one may read it
        return Outcome(status)

    def finished(self, record: Any) -> None:
        return None


def run_stages(
    definition_ref: str,
    target: str,
    config_files: Sequence[str] = (),
    overrides: Sequence[str] = (),
    force: Sequence[str] = (),
    upstream: str = "compute",
    timeout_min: float = 30.0,
    wait_timeout_min: float = 24 * 60.0,
) -> dict[str, tuple[str, str]]:
    """Run ``target`` and the stages it needs on every rank of this launch (see the module docstring).

    Args:
        definition_ref: the pipeline definition, ``module:attr`` (KEPT's by default).
        target: the stage to run (its ancestors are reused or computed first).
        config_files: YAML files (later wins); the definition's default file when empty.
        overrides: ``key=value`` overrides.
        force: stages to recompute even if stored.
        upstream: ``"compute"`` builds missing ancestors; ``"reuse"`` raises if one is missing.
        timeout_min: timeout of the training collectives (DDP, checkpoint agreement).
        wait_timeout_min: how long the other ranks wait for rank 0 to build a stage alone.

    Returns:
        stage -> (key, status). On rank 0 the store's status (``computed``, ``reused``, ``forced``, ...); on
        the other ranks ``joined`` (trained it with rank 0), ``reused``, or ``rank0`` (rank 0 built it alone).

    Raises:
        LaunchError: unknown target or forced stage, the target is disabled by the config, or the world size
            does not divide the ``grad_accum`` of a fine-tuning stage to train (``world_size_problems``).
        ConfigError: a config file or override is invalid.
        StageInputError: ``upstream="reuse"`` and an ancestor is not in the store.
    """
    from kept_lib.engine.stage_api import StageInputError

    definition = load_definition(definition_ref)
    if target not in definition.graph.names:
        raise LaunchError(f"unknown stage {target!r}; stages: {', '.join(definition.graph.names)}")
    if problem := unknown_force(definition.graph.names, force):
        raise LaunchError(problem)
    cfg = definition.load_config(config_files, overrides)
    # every rank, before torch loads: the ranks' floats then depend on neither their CPU nor its threads
    apply_numerics(getattr(getattr(cfg, "run", None), "numerics", "native"))
    try:
        the_plan = plan(definition.graph, cfg, until=target)
    except ValueError as e:  # an enabled stage needs a disabled one
        raise LaunchError(str(e)) from None
    if target not in the_plan:
        raise LaunchError(f"stage {target!r} is disabled in this configuration")
    store = ArtifactStore.for_config(cfg)
    if upstream == "reuse" and (missing := the_plan.missing_ancestors(store, target)):
        raise StageInputError(f"stage {target} needs {missing}, not in {store.root}; run with --upstream compute")

    ranks = _Ranks(_training_device_is_cpu(cfg), timeout_min, wait_timeout_min)
    _check_world_size(ranks, the_plan, cfg, store, force)  # before rank 0 builds anything
    rank0 = ranks.rank == 0
    backend = TorchrunBackend(ranks, store, cfg, show_progress=rank0 and getattr(getattr(cfg, "run", None), "show_progress", True),
                              log=log if rank0 else None)
    record = None
    if rank0:  # one record per launch, rank 0's
        record = new_record(store, cfg, f"launch --stage {target} (data parallel, {ranks.world} ranks)",
                            definition.config_files(config_files), overrides)
    with stage_lines_off():  # main() prints the launch's table once every stage is done
        result = execute(the_plan, store, backend, record=record, force=set(force))
    return {name: (ref["key"], ref["status"]) for name, ref in result["stages"].items()}


def world_size_problems(the_plan: Any, cfg: Any, world: int) -> dict[str, str]:
    """Fine-tuning stages of ``the_plan`` whose ``grad_accum`` ``world`` ranks cannot share -> the error message.

    A ``W``-rank run accumulates ``grad_accum / W`` micro-batches per rank and step, so that it trains what
    one process trains (``kept_lib.finetune.batch_plan.grad_accum_per_rank``). A pure function of the config:
    every rank gets the same answer.
    """
    if world == 1:
        return {}
    from kept_lib.finetune.config import LoRAStageConfig
    from kept_lib.finetune.batch_plan import grad_accum_per_rank

    problems: dict[str, str] = {}
    for s in the_plan.stages:
        section = getattr(cfg, s.name, None)
        if is_data_parallel(s) and isinstance(section, LoRAStageConfig):
            try:
                grad_accum_per_rank(section, world, field=f"{s.name}.grad_accum")
            except ValueError as e:
                problems[s.name] = str(e)
    return problems


def _check_world_size(ranks: _Ranks, the_plan: Any, cfg: Any, store: ArtifactStore, force: Sequence[str]) -> None:
    """Raise ``LaunchError`` on every rank if this launch would have to train a stage its world cannot share.

    Stages whole in the store (and not forced) are reused, not trained, so they do not count; rank 0 alone
    looks at the store and tells the others, so all ranks fail or go on together.
    """
    problems = world_size_problems(the_plan, cfg, ranks.world)
    if not problems:  # the same on every rank: either all ranks take the broadcast below or none does
        return
    names = list(problems)
    first = -1
    if ranks.rank == 0:
        first = next((i for i, n in enumerate(names)
                      if n in force or store.check(n, the_plan.get(n).key) is not None), -1)
    first = ranks.broadcast_int(first)
    if first >= 0:
        raise LaunchError(problems[names[first]])


def _data_parallel_stage(ranks: _Ranks, store: ArtifactStore, stage: PlannedStage, cfg: Any, force: bool,
                         show_progress: bool) -> str:
    """Build (or reuse) one fine-tuning stage with every rank; returns this rank's status."""
    stage_log = logging.getLogger(f"kept.{stage.name}")
    if ranks.rank == 0:
        leader = _AnnouncingStore(store, lambda: ranks.broadcast_int(_BUILD))
        _, status = run_planned_stage(leader, stage, cfg, force=force, show_progress=show_progress, log=stage_log)
        if leader.announced:
            ranks.barrier()  # committed: the other ranks may read it
        else:  # whole already (maybe built by another process meanwhile): nothing to join
            ranks.broadcast_int(_REUSE)
        return status
    if ranks.broadcast_int(-1) == _BUILD:
        _, status = run_planned_stage(_JoiningStore(store, ranks.rank, ranks.barrier), stage, cfg,
                                      show_progress=False, log=stage_log)
        return status
    return "reused"


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m flows.finetune_launch",
                                 description="Run a fine-tuning stage data-parallel under torchrun / accelerate.")
    ap.add_argument("--stage", required=True, metavar="NAME",
                    help="the stage to run (its ancestors reused or computed)")
    ap.add_argument("--config", "-c", action="append", default=[], metavar="FILE",
                    help="YAML config (repeatable; later wins)")
    ap.add_argument("--store", metavar="DIR", help="artifact store root (default $KEPT_ARTIFACTS or ./artifacts)")
    ap.add_argument("--force", action="append", default=[], metavar="STAGE",
                    help="recompute STAGE even if stored (repeatable)")
    ap.add_argument("--upstream", choices=["reuse", "compute"], default="compute",
                    help="'reuse' fails if an ancestor is not in the store")
    ap.add_argument("--timeout-min", type=float, default=30.0, help="timeout of the training collectives (minutes)")
    ap.add_argument("--wait-timeout-min", type=float, default=24 * 60.0,
                    help="how long the other ranks wait for rank 0 to build a stage alone (minutes)")
    ap.add_argument("--pipeline", default=KEPT_PIPELINE, metavar="MODULE:ATTR", help=argparse.SUPPRESS)
    ap.add_argument("-v", "--verbose", action="store_true")
    ap.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. stage_c.grad_accum=2")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    from kept_lib.engine.config_loading import ConfigError
    from kept_lib.engine.stage_api import StageInputError
    from kept_lib.engine.store import StoreError

    args = _parser().parse_args(argv)
    rank = int(os.environ.get("RANK", "0"))
    level = logging.DEBUG if args.verbose else (logging.INFO if rank == 0 else logging.WARNING)
    logging.basicConfig(level=level, format=f"[rank {rank}] %(levelname)s %(name)s: %(message)s")
    overrides = list(args.overrides)
    if args.store:
        overrides.append(f"store.root={args.store}")
        os.environ["KEPT_ARTIFACTS"] = str(Path(args.store).expanduser().resolve())
    started = time.perf_counter()
    try:
        done = run_stages(args.pipeline, args.stage, args.config, overrides, args.force, args.upstream,
                          args.timeout_min, args.wait_timeout_min)
    except (ConfigError, StoreError, StageInputError, LaunchError) as e:
        print(f"kept launch [rank {rank}]: {e}", file=sys.stderr)
        return 2
    if rank == 0:
        width = max(len(n) for n in done)
        print(f"kept launch: {len(done)} stages in {time.perf_counter() - started:.1f} s", file=sys.stderr)
        for name, (key, status) in done.items():
            print(f"  {name:<{width}}  {key[:12]}  {status}", file=sys.stderr)
    return 0


__all__ = ["DATA_PARALLEL_MODULE", "LaunchError", "is_data_parallel", "main", "run_stages", "world_size_problems"]


if __name__ == "__main__":
    sys.exit(main())

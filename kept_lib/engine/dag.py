"""Stage declarations, the DAG, planning (every artifact key is known before anything runs) and running one stage.

A stage is declared once, next to its code, with :func:`stage`: its name, the config sections that go
into its key, an optional ``enabled`` switch; its function's parameters after ``ctx`` are its inputs. A
pipeline's DAG is one plain function that calls each stage with its parents, top to bottom
(kept_lib/pipeline.py has KEPT's)::

    def dag(stage):
        source = stage(run_source)
        stage(run_total, stage(run_double, source))

A parent passed positionally is bound to the input of its own name (``run_double(ctx, source)``); one
passed by keyword to the input that keyword names, a role (``stage(run_stage_c, start=stage_b or
stage_a or base, ...)``). The DAG is the only place parents are written. :func:`trace` runs it with a
recording ``stage`` to get the stage list and, for a configuration, each stage's parents and their
binding, checked against the function's signature (a mismatch is an error naming both sides); a stage
switched off comes back falsy, so ``stage_b or stage_a or backbone`` picks the last enabled model. The
Prefect flow runs the same function with a ``stage`` that submits tasks. ``plan`` derives each key from
the stage's code version, its resolved config sections and its parents' keys, so a change anywhere
recomputes exactly that stage and its descendants. ``run_planned_stage`` is what a Prefect task calls; it
needs no Prefect.
"""

from __future__ import annotations

import importlib
import json
import logging
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

from pydantic import BaseModel, ValidationError

from kept_lib.engine.codeversion import code_version
from kept_lib.engine.config_loading import load_config
from kept_lib.engine.stage_api import ArtifactView, StageContext, StageInputError, StageSpec, sequential_map
from kept_lib.engine.run_history import run_config_facts
from kept_lib.engine.run_config import CacheBudget
from kept_lib.engine.artifact_keys import artifact_key, digest
from kept_lib.engine.store import ArtifactStore
from kept_lib.engine.store_errors import StageContractError  # noqa: F401 (re-exported)


@dataclass(frozen=True)
class Skipped:
    """What the DAG gets for a stage this configuration switches off (or a run does not reach).

    It is falsy, so ``stage_b or stage_a or backbone`` reads "the last enabled one"; passing it on as a
    parent is an error that names it."""

    name: str

    def __bool__(self) -> bool:
        return False


Handle = Any  # what a DAG's ``stage`` call returns: a PlannedStage, an ArtifactRef, a stage name; or Skipped
Compose = Callable[..., Handle]  # ``stage(spec, *parents, **roles) -> handle``: the one argument of a DAG function
Dag = Callable[[Compose], Any]


def handle_name(handle: Handle) -> str:
    """The stage name behind a DAG handle."""
    if isinstance(handle, str):
        return handle
    for attr in ("name", "stage"):
        value = getattr(handle, attr, None)
        if isinstance(value, str):
            return value
    raise TypeError(f"{handle!r} is not a stage of this DAG")


@dataclass(frozen=True)
class TracedStage:
    """One stage as a DAG function wires it for one configuration: its declaration, its parents (stage
    names, in the order of its function's parameters) and ``inputs``: which parent each parameter gets."""

    spec: StageSpec
    parents: tuple[str, ...]
    inputs: dict[str, str] = field(default_factory=dict)


class DagError(ValueError):
    """A DAG line does not fit its stage: an unknown, disabled or later parent, or a mismatch between the
    parents it gives and the inputs the stage function takes."""


def trace(dag: Dag, cfg: Any = None) -> list[TracedStage]:
    """Run ``dag`` with a recording ``stage``: the stages it calls, in call order, with their parents.

    ``cfg`` None records every stage (the static graph); otherwise stages whose ``enabled(cfg)`` is false
    come back as :class:`Skipped` and are not recorded. A positional parent is bound to the input of its
    stage's name, a keyword one (a role) to the input the keyword names.

    Raises:
        DagError: a stage declared twice, given a parent that is disabled (or not a stage of the DAG), an
            input given twice, or parents that do not fit its function's inputs (both sides named).
    """
    traced: dict[str, TracedStage] = {}

    def record(spec: StageSpec, *parents: Handle, **roles: Handle) -> Handle:
        if not isinstance(spec, StageSpec):
            raise TypeError(f"the DAG called stage() with {spec!r}, not a function declared with @stage")
        if spec.name in traced:
            raise DagError(f"stage {spec.name!r} declared twice")
        if cfg is not None and not spec.enabled(cfg):
            return Skipped(spec.name)
        inputs: dict[str, str] = {}  # input parameter -> parent stage
        for role, p in [*((None, p) for p in parents), *roles.items()]:
            if isinstance(p, Skipped):
                raise DagError(f"stage {spec.name!r} needs {p.name!r}, which is disabled in this configuration")
            name = handle_name(p)
            if name not in traced:
                raise DagError(f"stage {spec.name!r} is given {name!r}, which the DAG has not called before it")
            if (role or name) in inputs:
                raise DagError(f"stage {spec.name!r}: the DAG gives its input {role or name!r} twice")
            inputs[role or name] = name
        if problem := spec.binding_problem(inputs):
            raise DagError(problem)
        inputs = {param: inputs[param] for param in spec.inputs if param in inputs}  # the signature's order
        traced[spec.name] = TracedStage(spec, tuple(dict.fromkeys(inputs.values())), inputs)
        return spec.name

    dag(record)
    return list(traced.values())


class PlannedStage(BaseModel):
    """A stage with everything that determines its artifact resolved (JSON-serialisable)."""

    name: str
    key: str
    entry: str
    parents: dict[str, str]  # parent stage -> parent key
    inputs: dict[str, str] = {}  # input parameter of the stage function -> parent stage (the DAG's binding)
    config: dict[str, Any]  # resolved config sections in the key
    code_version: str  # the stage code's version, with the DAG's role bindings folded in when it has roles
    code_modules: list[str]
    outputs: list[str] = []  # the files the stage declares (``@stage(outputs=...)``): every artifact has them


class Plan(BaseModel):
    stages: list[PlannedStage]

    def get(self, name: str) -> PlannedStage | None:
        return next((s for s in self.stages if s.name == name), None)

    def __contains__(self, name: str) -> bool:
        return self.get(name) is not None

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.stages]

    def outputs_markdown(self) -> str:
        """The table of every stage's declared outputs (``@stage(outputs=...)``) that docs/contracts.md shows."""
        rows = [f"| {s.name} | {', '.join(f'`{o}`' for o in s.outputs) or '-'} |" for s in self.stages]
        return "\n".join(["| stage | files every artifact has (declared with `@stage(outputs=...)`) |", "| --- | --- |", *rows])

    def missing_ancestors(self, store: ArtifactStore, stage: str) -> str:
        """``stage/key`` of every planned stage but ``stage`` that ``store`` lacks whole, comma-joined ("" if none):
        what a run that may only reuse upstream artifacts (``upstream="reuse"``) would have to compute."""
        return ", ".join(f"{s.name}/{s.key[:12]}" for s in self.stages
                         if s.name != stage and store.check(s.name, s.key) is not None)


@dataclass(frozen=True)
class StageGraph:
    """A pipeline's DAG: a function that calls ``stage(spec, *parents)`` once per stage, top to bottom.

    Everything else is derived from that one function: the stage list (for tasks, flows, deployments and
    tests), the parents of each stage for a configuration, and the plan.
    """

    dag: Dag

    @cached_property
    def stages(self) -> tuple[StageSpec, ...]:
        """Every stage the DAG can run, in its order (each stage enabled)."""
        return tuple(t.spec for t in trace(self.dag))

    def spec(self, name: str) -> StageSpec:
        for s in self.stages:
            if s.name == name:
                return s
        raise KeyError(f"unknown stage {name!r}; stages: {', '.join(self.names)}")

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.stages]

    def outputs_markdown(self) -> str:
        """The table of every stage's declared outputs (``@stage(outputs=...)``) that docs/contracts.md shows."""
        rows = [f"| {s.name} | {', '.join(f'`{o}`' for o in s.outputs) or '-'} |" for s in self.stages]
        return "\n".join(["| stage | files every artifact has (declared with `@stage(outputs=...)`) |", "| --- | --- |", *rows])

    def wiring(self, cfg: Any) -> list[TracedStage]:
        """The enabled stages of ``cfg`` with their parents, in DAG order."""
        return trace(self.dag, cfg)

    def ancestors(self, name: str, cfg: Any) -> list[str]:
        """``name`` and every stage it depends on under ``cfg``, in graph order."""
        wiring = {t.spec.name: t for t in self.wiring(cfg)}
        needed: set[str] = set()
        stack = [name]
        while stack:
            n = stack.pop()
            if n in needed:
                continue
            needed.add(n)
            if n in wiring:
                stack.extend(wiring[n].parents)
        return [s for s in self.names if s in needed]


def section_dump(cfg: BaseModel, section: str) -> dict[str, Any]:
    try:
        value = getattr(cfg, section)
    except AttributeError:
        raise KeyError(f"pipeline config has no section {section!r}") from None
    return value.model_dump(mode="json")


def plan(graph: StageGraph, cfg: BaseModel, until: str | Iterable[str] | None = None) -> Plan:
    """Resolve keys for the enabled stages (all, or those needed for ``until``), in graph order.

    Raises:
        DagError: an enabled stage depends on a disabled one, or a DAG line does not fit its stage's inputs.
    """
    wiring = graph.wiring(cfg)
    if until is None:
        wanted = {t.spec.name for t in wiring}
    else:
        targets = [until] if isinstance(until, str) else list(until)
        wanted = {a for t in targets for a in graph.ancestors(t, cfg)}
    planned: dict[str, PlannedStage] = {}
    # ``run`` is in no key (where the store is, progress bars), but its numeric mode decides the bytes: a
    # reproducible run must never reuse a native artifact of the same config (docs/reproducibility.md).
    numerics = getattr(getattr(cfg, "run", None), "numerics", "native")
    for traced in wiring:
        spec = traced.spec
        if spec.name not in wanted:
            continue
        parents = {p: planned[p].key for p in traced.parents}
        config = {s: section_dump(cfg, s) for s in spec.sections}
        version, modules = code_version(spec.entry)
        roles = {param: parent for param, parent in traced.inputs.items() if param != parent}
        if roles:  # which parent plays which role is the DAG's, not the function's: part of what the key names
            version = digest({"code": version, "roles": roles}, len(version))
        if numerics != "native":  # the reproducible mode computes other floats: another result, another key
            version = digest({"code": version, "numerics": numerics}, len(version))
        planned[spec.name] = PlannedStage(
            name=spec.name,
            key=artifact_key(spec.name, version, config, parents),
            entry=spec.entry,
            parents=parents,
            inputs=traced.inputs,
            config=config,
            code_version=version,
            code_modules=modules,
            outputs=list(spec.outputs),
        )
    return Plan(stages=list(planned.values()))


@dataclass(frozen=True)
class PipelineDefinition:
    """A stage graph with the config model that parameterises it (KEPT's is ``kept_lib.pipeline:KEPT``).

    Attributes:
        name: shown in run records and Prefect.
        graph: the stages.
        config_model: the pydantic model of the whole pipeline config (one section per stage).
        default_config: the YAML file loaded when the user names none; None: the config model's own defaults,
            which the overrides then change field by field (as they would a file holding them).
    """

    name: str
    graph: StageGraph
    config_model: type[BaseModel]
    default_config: str | None = None

    @classmethod
    def from_dag(cls, name: str, dag: Dag, config_model: type[BaseModel], default_config: str | None = None
                 ) -> PipelineDefinition:
        return cls(name=name, graph=StageGraph(dag), config_model=config_model, default_config=default_config)

    def config_files(self, files: Sequence[str] = ()) -> list[str]:
        """``files``, or this definition's default config file when none is named."""
        return list(files) or ([self.default_config] if self.default_config else [])

    def load_config(self, files: Sequence[str] = (), overrides: Sequence[str] = ()) -> BaseModel:
        """The validated config from ``config_files(files)`` and ``key=value`` overrides (``ConfigError`` if bad);
        with no file at all, the overrides apply to the config model's defaults."""
        files = self.config_files(files)
        return load_config(self.config_model, files, overrides, base=None if files else self._defaults())

    def _defaults(self) -> dict[str, Any] | None:
        """The config model's defaults as a config tree; None for a model with a field that has no default."""
        try:
            return self.config_model().model_dump(mode="json")
        except ValidationError:
            return None


def import_object(ref: str) -> Any:
    """``"package.module:attr"`` → the object."""
    module, _, attr = ref.partition(":")
    if not attr:
        raise ValueError(f"{ref!r} is not of the form module:attribute")
    return getattr(importlib.import_module(module), attr)


def load_definition(ref: str) -> PipelineDefinition:
    d = import_object(ref)
    if not isinstance(d, PipelineDefinition):
        raise TypeError(f"{ref} is a {type(d).__name__}, not a PipelineDefinition")
    return d


def load_entry(entry: str) -> Callable[..., dict[str, Any]]:
    module, _, func = entry.partition(":")
    return getattr(importlib.import_module(module), func)


def run_planned_stage(
    store: ArtifactStore,
    stage: PlannedStage,
    cfg: BaseModel,
    force: bool = False,
    show_progress: bool = True,
    log: logging.Logger | None = None,
    parallel_map: Callable[[Callable[[Any], Any], Sequence[Any]], list[Any]] | None = None,
    processes: int = 1,
) -> tuple[ArtifactView, str]:
    """Reuse or compute one planned stage; its parents must already be in the store.

    Returns:
        (the artifact, "reused" | "computed" | "forced" | "repaired").
    """
    log = log or logging.getLogger(f"kept.{stage.name}")
    unknown = sorted(set(stage.inputs.values()) - set(stage.parents))
    if unknown:
        raise StageInputError(f"stage {stage.name!r}: inputs bound to {unknown}, which are not among its parents")
    parents: dict[str, ArtifactView] = {}
    for name, key in stage.parents.items():
        view = store.get(name, key)
        if view is None:
            raise StageInputError(
                f"stage {stage.name!r} needs parent {name}/{key[:12]}, which is not in the store {store.root}; "
                f"run its upstream stages first (`kept run --stage {stage.name}` computes them)"
            )
        parents[name] = view

    sections = {s: getattr(cfg, s) for s in stage.config}
    own = list(stage.config)[-1]
    run_cfg = getattr(cfg, "run", None)  # a pipeline's RunConfig (how it runs: workers, cache bounds); None in none

    def build(out_dir, checkpoint_dir):
        fn = load_entry(stage.entry)
        ctx = StageContext(
            stage=stage.name,
            config=sections[own],
            sections=sections,
            parents=parents,
            out_dir=out_dir,
            checkpoint_dir=checkpoint_dir,
            log=log,
            show_progress=show_progress,
            map=parallel_map or sequential_map,
            key=stage.key,
            processes=processes,
            loader_workers=run_cfg.loader_workers.get(stage.name, 0) if run_cfg is not None else 0,
            cache_mib=run_cfg.cache_mib if run_cfg is not None else CacheBudget(),
            run=run_config_facts(cfg, stage.code_version),
        )
        summary = fn(ctx, **{param: parents[parent] for param, parent in stage.inputs.items()})
        if summary is None:
            summary = {}
        if not isinstance(summary, dict):
            raise TypeError(f"{stage.entry} returned {type(summary).__name__}, expected a summary dict")
        json.dumps(summary, default=str)  # a summary must be JSON
        return summary

    manifest_fields = {
        "parents": stage.parents,
        "inputs": stage.inputs,
        "config": stage.config,
        "code_version": stage.code_version,
        "code_modules": stage.code_modules,
        "entry": stage.entry,
        "outputs": stage.outputs,
    }
    return store.compute(stage.name, stage.key, build, manifest_fields, force=force)

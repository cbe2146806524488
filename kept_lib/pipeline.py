"""The stage graph, planning (every artifact key is known before anything runs) and running one stage.

A stage is declared once, as data (``StageSpec``): its entry point, the config sections that go into its
key, and its parents (which may depend on the config — e.g. Stage B reads the backbone when Stage A is
switched off). ``plan`` walks the graph in order and derives each key from the stage's code version,
its resolved config sections and its parents' keys, so a change anywhere recomputes exactly that stage
and its descendants. ``run_planned_stage`` is what a Prefect task calls; it needs no Prefect.
"""

from __future__ import annotations

import importlib
import json
import logging
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from pydantic import BaseModel

from kept_lib.codeversion import code_version
from kept_lib.configuration import load_config
from kept_lib.stage_api import ArtifactView, StageContext, StageInputError, sequential_map
from kept_lib.store import ArtifactStore, artifact_key

ParentsFn = Callable[[Any], Sequence[str]]


@dataclass(frozen=True)
class StageSpec:
    """One stage of the DAG.

    Attributes:
        name: stage name, also the artifact folder name.
        entry: ``"module:function"`` of its ``run_*(ctx) -> summary`` function in kept_lib.
        sections: config sections that go into its key; ``sections[-1]`` is the stage's own config.
        parents: parent stage names, or a function of the pipeline config returning them.
        enabled: a function of the pipeline config; a disabled stage is skipped (an ablation switch).
        description: one line for ``kept stages`` and the docs.
    """

    name: str
    entry: str
    sections: tuple[str, ...]
    parents: Sequence[str] | ParentsFn = ()
    enabled: Callable[[Any], bool] = field(default=lambda cfg: True)
    description: str = ""

    def parent_names(self, cfg: Any) -> list[str]:
        return list(self.parents(cfg) if callable(self.parents) else self.parents)

    @property
    def module(self) -> str:
        return self.entry.split(":")[0]


class PlannedStage(BaseModel):
    """A stage with everything that determines its artifact resolved (JSON-serialisable)."""

    name: str
    key: str
    entry: str
    parents: dict[str, str]  # parent stage -> parent key
    config: dict[str, Any]  # resolved config sections in the key
    code_version: str
    code_modules: list[str]


class Plan(BaseModel):
    stages: list[PlannedStage]

    def get(self, name: str) -> PlannedStage | None:
        return next((s for s in self.stages if s.name == name), None)

    def __contains__(self, name: str) -> bool:
        return self.get(name) is not None

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.stages]

    def missing_ancestors(self, store: ArtifactStore, stage: str) -> str:
        """``stage/key`` of every planned stage but ``stage`` that ``store`` lacks whole, comma-joined ("" if none):
        what a run that may only reuse upstream artifacts (``upstream="reuse"``) would have to compute."""
        return ", ".join(f"{s.name}/{s.key[:12]}" for s in self.stages
                         if s.name != stage and store.check(s.name, s.key) is not None)


@dataclass(frozen=True)
class StageGraph:
    """An ordered list of stages (the order is a valid topological order)."""

    stages: tuple[StageSpec, ...]

    def __post_init__(self) -> None:
        seen: set[str] = set()
        for s in self.stages:
            if s.name in seen:
                raise ValueError(f"stage {s.name!r} declared twice")
            seen.add(s.name)

    def spec(self, name: str) -> StageSpec:
        for s in self.stages:
            if s.name == name:
                return s
        raise KeyError(f"unknown stage {name!r}; stages: {', '.join(self.names)}")

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.stages]

    def ancestors(self, name: str, cfg: Any) -> list[str]:
        """``name`` and every stage it depends on, in graph order."""
        needed: set[str] = set()
        stack = [name]
        while stack:
            n = stack.pop()
            if n in needed:
                continue
            needed.add(n)
            stack.extend(self.spec(n).parent_names(cfg))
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
        ValueError: an enabled stage depends on a disabled or unknown one.
    """
    if until is None:
        wanted = set(graph.names)
    else:
        targets = [until] if isinstance(until, str) else list(until)
        wanted = {a for t in targets for a in graph.ancestors(t, cfg)}
    planned: dict[str, PlannedStage] = {}
    for spec in graph.stages:
        if spec.name not in wanted or not spec.enabled(cfg):
            continue
        parents = {}
        for p in spec.parent_names(cfg):
            if p not in planned:
                state = "disabled" if p in graph.names else "unknown"
                raise ValueError(f"stage {spec.name!r} needs {p!r}, which is {state} in this configuration")
            parents[p] = planned[p].key
        config = {s: section_dump(cfg, s) for s in spec.sections}
        version, modules = code_version(spec.module)
        planned[spec.name] = PlannedStage(
            name=spec.name,
            key=artifact_key(spec.name, version, config, parents),
            entry=spec.entry,
            parents=parents,
            config=config,
            code_version=version,
            code_modules=modules,
        )
    return Plan(stages=list(planned.values()))


@dataclass(frozen=True)
class PipelineDefinition:
    """A stage graph with the config model that parameterises it (KEPT's is ``kept_lib.graph:KEPT``).

    Attributes:
        name: shown in run records and Prefect.
        graph: the stages.
        config_model: the pydantic model of the whole pipeline config (one section per stage).
        default_config: the YAML file loaded when the user names none (may be None).
    """

    name: str
    graph: StageGraph
    config_model: type[BaseModel]
    default_config: str | None = None

    def config_files(self, files: Sequence[str] = ()) -> list[str]:
        """``files``, or this definition's default config file when none is named."""
        return list(files) or ([self.default_config] if self.default_config else [])

    def load_config(self, files: Sequence[str] = (), overrides: Sequence[str] = ()) -> BaseModel:
        """The validated config from ``config_files(files)`` and ``key=value`` overrides (``ConfigError`` if bad)."""
        return load_config(self.config_model, self.config_files(files), overrides)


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


def load_entry(entry: str) -> Callable[[StageContext], dict[str, Any]]:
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
) -> tuple[ArtifactView, str]:
    """Reuse or compute one planned stage; its parents must already be in the store.

    Returns:
        (the artifact, "reused" | "computed" | "forced" | "repaired").
    """
    log = log or logging.getLogger(f"kept.{stage.name}")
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
        )
        summary = fn(ctx)
        if summary is None:
            summary = {}
        if not isinstance(summary, dict):
            raise TypeError(f"{stage.entry} returned {type(summary).__name__}, expected a summary dict")
        json.dumps(summary, default=str)  # a summary must be JSON
        return summary

    manifest_fields = {
        "parents": stage.parents,
        "config": stage.config,
        "code_version": stage.code_version,
        "code_modules": stage.code_modules,
        "entry": stage.entry,
    }
    return store.compute(stage.name, stage.key, build, manifest_fields, force=force)

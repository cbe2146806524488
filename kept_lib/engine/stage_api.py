"""The contract between a stage's library code and the artifact store, and how a stage is declared.

Every stage is one function ``run_<stage>_stage(ctx: StageContext, <inputs>) -> dict`` in its package's
``stage.py``, declared with :func:`stage` (its name and the config sections of its key); the function
only adapts the context to the package's pure functions. Its parameters after ``ctx`` are its inputs:
each is a parent artifact (an :class:`ArtifactView`), bound by name when the DAG is traced
(``def run_kb_stage(ctx, dataset, clips, encoder)``, or a role such as ``start`` that the DAG names), so
the signature says what the stage reads. Keyword-only parameters (after ``*``) are options a caller may
pass (tests, benches), never parents. The function writes every file it produces under ``ctx.out_dir``
(a private temporary folder that the store renames into place atomically once the function returns),
and returns a small JSON-serialisable dict of summary metrics that goes into the artifact's manifest. It
never writes anywhere else, never imports prefect, and never fakes a result: if an input is missing it
raises a ``StageInputError`` naming the file or field.
"""

from __future__ import annotations

import inspect
import json
import logging
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel

from kept_lib.engine.run_config import CacheBudget

T = TypeVar("T")
R = TypeVar("R")


def sequential_map(fn: Callable[[T], R], items: Sequence[T]) -> list[R]:
    """The default ``StageContext.map``: one item after the other, in this process."""
    return [fn(item) for item in items]


class StageInputError(ValueError):
    """A stage's input (a file, a table, a field of a parent artifact) is missing or invalid."""


@dataclass(frozen=True)
class ArtifactView:
    """Read-only view of a finished artifact folder ``<root>/<stage>/<key>/``.

    Attributes:
        stage: the stage that produced it.
        key: its content-addressed key.
        path: absolute path of the artifact folder.
        manifest: the parsed manifest.json (stage, key, parents, config, code_version, files, summary, ...).
    """

    stage: str
    key: str
    path: Path
    manifest: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)

    @property
    def summary(self) -> dict[str, Any]:
        return self.manifest.get("summary", {})

    @property
    def config(self) -> dict[str, Any]:
        return self.manifest.get("config", {})

    def file(self, relative: str) -> Path:
        """Absolute path of a file inside the artifact; raises StageInputError if it is absent."""
        p = (self.path / relative).resolve()
        if self.path.resolve() not in p.parents and p != self.path.resolve():
            raise StageInputError(f"{relative!r} points outside artifact {self.stage}/{self.key}")
        if not p.exists():
            raise StageInputError(f"artifact {self.stage}/{self.key} has no file {relative!r} ({p})")
        return p

    def read_parquet(self, relative: str, columns: Sequence[str] = ()) -> Any:
        """A Parquet file of the artifact as a DataFrame; unreadable or lacking ``columns`` -> StageInputError."""
        import pandas as pd

        path = self.file(relative)
        try:
            df = pd.read_parquet(path)
        except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a corrupt file
            raise StageInputError(f"{self.stage}/{self.key}/{relative}: unreadable parquet ({e})") from e
        missing = [c for c in columns if c not in df.columns]
        if missing:
            raise StageInputError(f"{self.stage}/{self.key}/{relative}: missing columns {missing}")
        return df

    def read_json(self, relative: str) -> Any:
        with open(self.file(relative), encoding="utf-8") as f:
            return json.load(f)


class MissingParent:
    """Stands for an input that a direct call of a stage (a test, a bench) gives no parent for.

    A planned run always binds every input (the DAG is checked at plan time). Called directly, a stage may
    not need every input for what it is asked (the kb stage with an ``embed_fn`` reads no encoder), so
    the absence is reported when the stage first reads the input, as a missing file would be."""

    def __init__(self, stage: str, name: str, parents: Sequence[str]):
        self._message = f"stage {stage!r} needs parent artifact {name!r}; has {sorted(parents)}"

    def __getattr__(self, attr: str) -> Any:
        raise StageInputError(self._message)

    def __repr__(self) -> str:
        return f"MissingParent({self._message!r})"


@dataclass
class StageContext:
    """What a stage function receives.

    Attributes:
        stage: stage name (``"clips"``, ``"encoder"``, ...).
        config: the stage's own resolved, typed config section (a pydantic model).
        sections: every config section in this stage's key by name, e.g. ``{"vlm": VLMConfig, "stage_a":
            LoRAStageConfig}`` for stage_a (``sections[stage] is config``).
        parents: every parent artifact by stage name, for what concerns them all (the provenance a report
            prints); the stage reads its inputs through its parameters.
        out_dir: the temporary folder to write this artifact's files into.
        checkpoint_dir: a stable folder for resumable state (training checkpoints) keyed like the artifact,
            outside ``out_dir`` so it survives a crash; the store deletes it once the artifact is committed.
        log: a logger; under Prefect it is forwarded to the run's log.
        show_progress: whether ``progress`` draws a bar (off in tests and CI).
        map: ``map(fn, items) -> list`` for embarrassingly parallel work (clip shards, embedding batches,
            prediction shards). Sequential by default; under ``run.task_runner=dask`` it fans the items out
            over the Dask cluster. ``fn`` must be a module-level function and items/results picklable.
        key: the key the artifact will have, for files that name what they are (the evaluation report).
        run: the run computing it (``kept_lib.engine.lineage.run_config_facts``), for the same files.
        processes: worker processes the stage may start for independent CPU work on this machine
            (``run.local_processes``; 1 under Dask and outside a run). The artifact must not depend on it.
        loader_workers: worker processes that prepare the stage's training batches ahead of its steps
            (``run.loader_workers[stage]``; 0: in this process). The artifact must not depend on it.
        cache_mib: byte bounds of the stage's memo caches (``run.cache_mib``); speed and memory only.
    """

    stage: str
    config: BaseModel
    parents: dict[str, ArtifactView]
    out_dir: Path
    sections: dict[str, BaseModel] = field(default_factory=dict)
    checkpoint_dir: Path | None = None
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("kept"))
    show_progress: bool = True
    map: Callable[[Callable[[Any], Any], Sequence[Any]], list[Any]] = sequential_map
    key: str = ""  # the artifact's key (planned before it is computed); "" outside the store (tests, demos)
    # The run computing it (lineage.run_config_facts: config digest, differences from the defaults, code
    # version, machine), for files that say what made them (the evaluation report); {} outside a run.
    run: dict[str, Any] = field(default_factory=dict)
    processes: int = 1
    loader_workers: int = 0
    cache_mib: CacheBudget = field(default_factory=CacheBudget)

    def progress(self, iterable: Iterable[T], total: int | None = None, desc: str | None = None,
                 status: Callable[[], str] | None = None) -> Iterator[T]:
        """Wrap a long loop so the user sees progress (tqdm on a terminal, periodic lines otherwise);
        ``status()`` adds the loop's own state to each line (``"loss 1.96"``)."""
        from kept_lib.engine.progress import track

        return track(iterable, total=total, desc=desc or self.stage, enabled=self.show_progress, log=self.log,
                     status=status)

    def write_json(self, relative: str, obj: Any) -> Path:
        p = self.out_dir / relative
        p.parent.mkdir(parents=True, exist_ok=True)
        with open(p, "w", encoding="utf-8") as f:
            json.dump(obj, f, indent=2, sort_keys=True, default=str)
        return p


@dataclass(frozen=True)
class StageSpec:
    """What a stage is, declared once with its code by :func:`stage` (parents come from the pipeline's DAG).

    Attributes:
        name: stage name, also the artifact folder name.
        run: the stage function ``run(ctx: StageContext, *inputs) -> summary dict``.
        sections: config sections that go into its key; ``sections[-1]`` is the stage's own config.
        enabled: a function of the pipeline config; a disabled stage is skipped (an ablation switch).
        description: one line for ``kept plan`` and the docs.
        outputs: the files every artifact of the stage has, as paths relative to its folder (``fnmatch``
            patterns: ``index/*``): checked when it is built (a stage that does not write one is a bug) and
            when it is reused (an artifact without one is damaged and recomputed); docs/contracts.md names them.
    """

    name: str
    run: Callable[..., dict[str, Any] | None]
    sections: tuple[str, ...]
    enabled: Callable[[Any], bool] = field(default=lambda cfg: True)
    description: str = ""
    outputs: tuple[str, ...] = ()

    @cached_property
    def _input_parameters(self) -> tuple[inspect.Parameter, ...]:
        return tuple(p for p in list(inspect.signature(self.run).parameters.values())[1:]
                     if p.kind is inspect.Parameter.POSITIONAL_OR_KEYWORD)

    @property
    def inputs(self) -> tuple[str, ...]:
        """The stage's inputs: the names of its parameters after ``ctx`` (keyword-only options excluded)."""
        return tuple(p.name for p in self._input_parameters)

    @property
    def optional_inputs(self) -> frozenset[str]:
        """The inputs with a default (``dataset=None``): the DAG may leave them out."""
        return frozenset(p.name for p in self._input_parameters if p.default is not inspect.Parameter.empty)

    @property
    def signature(self) -> str:
        """``run_kb_stage(ctx, dataset, clips, encoder)``: the inputs as an error message names them."""
        shown = [p.name if p.default is inspect.Parameter.empty else f"{p.name}={p.default!r}"
                 for p in self._input_parameters]
        return f"{self.run.__name__}({', '.join(['ctx', *shown])})"

    def binding_problem(self, given: dict[str, str]) -> str:
        """Why the DAG's ``given`` (input parameter -> parent stage) does not fit the signature ("" if it does).

        Every input without a default needs a parent, and every parent needs an input of that name."""
        unknown = [p for p in given if p not in self.inputs]
        missing = [p for p in self.inputs if p not in given and p not in self.optional_inputs]
        if not unknown and not missing:
            return ""
        shown = ", ".join(stage if param == stage else f"{param}={stage}" for param, stage in given.items())
        why = [f"{', '.join(unknown)} is not a parameter of it" if unknown else "",
               f"no parent for {', '.join(missing)}" if missing else ""]
        return (f"stage {self.name!r}: the DAG gives it ({shown or 'no parents'}) but its function is "
                f"{self.signature}: {'; '.join(w for w in why if w)}")

    def __call__(self, ctx: StageContext, **given: Any) -> dict[str, Any] | None:
        """Run the stage on ``ctx`` with ``given`` inputs and options (a planned run gives every input).

        An input that ``given`` lacks is the parent of its name in ``ctx.parents``; one that is absent there
        too takes its default, or a :class:`MissingParent` that raises StageInputError when it is read
        (tests and benches call stages this way, with a context holding the parents they need)."""
        bound = dict(given)
        for p in self._input_parameters:
            if p.name in bound:
                continue
            if p.name in ctx.parents:
                bound[p.name] = ctx.parents[p.name]
            elif p.default is inspect.Parameter.empty:
                bound[p.name] = MissingParent(ctx.stage, p.name, list(ctx.parents))
        return self.run(ctx, **bound)

    @property
    def entry(self) -> str:
        """``"module:function"``: how a task in another process (Dask, a deployment) finds the code."""
        return f"{self.run.__module__}:{self.run.__name__}"

    @property
    def module(self) -> str:
        return self.run.__module__


def _check_stage_signature(name: str, fn: Callable[..., Any]) -> None:
    """A stage function is ``fn(ctx, <inputs>, *, <options with defaults>)``: no ``*args`` / ``**kwargs``."""
    params = list(inspect.signature(fn).parameters.values())
    if not params or params[0].kind is not inspect.Parameter.POSITIONAL_OR_KEYWORD:
        raise TypeError(f"stage {name!r}: {fn.__name__} must take the StageContext as its first parameter")
    for p in params[1:]:
        if p.kind in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD, inspect.Parameter.POSITIONAL_ONLY):
            raise TypeError(f"stage {name!r}: {fn.__name__} takes {p}; a stage's inputs are named parameters "
                            "(each bound to a parent by the DAG) and its options keyword-only")
        if p.kind is inspect.Parameter.KEYWORD_ONLY and p.default is inspect.Parameter.empty:
            raise TypeError(f"stage {name!r}: option {p.name!r} of {fn.__name__} needs a default (a run passes none)")


def stage(
    name: str,
    *,
    sections: Sequence[str],
    enabled: Callable[[Any], bool] | None = None,
    description: str = "",
    outputs: Sequence[str] = (),
) -> Callable[[Callable[..., dict[str, Any] | None]], StageSpec]:
    """Declare the function below as a stage; a pipeline's DAG calls it with its parents.

        @stage("kb", sections=("kb",), description="k-means + per-cluster HNSW knowledge base")
        def run_kb_stage(ctx: StageContext, dataset: ArtifactView, clips: ArtifactView,
                         encoder: ArtifactView) -> dict: ...

    The parameters after ``ctx`` are the stage's inputs (see the module docstring). The result is still
    callable with a ``StageContext`` (tests call stages directly, see :meth:`StageSpec.__call__`).

    Raises:
        TypeError: the function's signature is not a stage's.
    """
    if not sections:
        raise ValueError(f"stage {name!r}: give the config sections of its key (the last is its own)")

    def declare(fn: Callable[..., dict[str, Any] | None]) -> StageSpec:
        _check_stage_signature(name, fn)
        return StageSpec(name, fn, tuple(sections), enabled or (lambda cfg: True), description, tuple(outputs))

    return declare

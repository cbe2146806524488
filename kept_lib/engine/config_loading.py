"""Loading a typed pipeline config: class defaults ← YAML files ← ``key=value`` overrides.

Every value is validated by the pydantic model before any stage runs; an error names the dotted field
and the reason (``ConfigError: encoder.epochs: Input should be greater than 0 (got -1)``). Stricter than
pydantic's defaults: a key given twice in one YAML mapping, a boolean for a number field (``epochs: true``
would be 1) and an override with an empty key segment (``encoder..epochs=3``) are errors.
"""

from __future__ import annotations

import copy
import difflib
import types
import typing
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

M = TypeVar("M", bound=BaseModel)


class StoreConfig(BaseModel):
    """Where artifacts live. Not part of any artifact key (moving the store changes nothing)."""

    model_config = ConfigDict(extra="forbid")

    root: str | None = None  # artifact store root; None = $KEPT_ARTIFACTS or ./artifacts


class RunConfig(BaseModel):
    """How the pipeline is executed. Not part of any artifact key (it cannot change results)."""

    model_config = ConfigDict(extra="forbid")

    show_progress: bool = True  # progress bars / periodic progress log lines in long stages
    publish_prefect_artifacts: bool = True  # per-stage summary markdown + lineage table in Prefect
    task_runner: Literal["sequential", "dask"] = "sequential"  # dask: fan clips/embedding/predict work out
    dask_address: str | None = None  # tcp://scheduler:8786 of an existing cluster; None = local cluster
    dask_workers: int = Field(2, ge=1)  # workers of the local Dask cluster when dask_address is None
    local_processes: int | None = Field(None, ge=1)  # processes a sequential-runner stage may start for independent work (the synthetic world's scenes); None = this machine's cores, at most 4


class ConfigError(ValueError):
    """A config file or override is invalid; the message names the field and the reason."""


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"encoder.epochs=3"`` → (["encoder", "epochs"], 3). Values are YAML (``true``, ``[1, 2]``, ``null``)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} is not of the form key=value (e.g. encoder.epochs=3)")
    key, _, raw = text.partition("=")
    if not key.strip():
        raise ConfigError(f"override {text!r} has an empty key")
    path = [p.strip() for p in key.strip().split(".")]
    if not all(path):
        raise ConfigError(f"override {text!r}: the key {key.strip()!r} has an empty segment (e.g. encoder.epochs=3)")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as e:
        raise ConfigError(f"override {text!r}: the value is not valid YAML ({e})") from None
    return path, value


def _set_path(tree: dict[str, Any], path: Sequence[str], value: Any) -> None:
    node = tree
    for part in path[:-1]:
        nxt = node.get(part)
        if not isinstance(nxt, dict):
            nxt = {}
            node[part] = nxt
        node = nxt
    node[path[-1]] = value


def deep_merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in update.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


class _DuplicateKey(yaml.YAMLError):
    pass


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses a key given twice in one mapping (plain YAML keeps the last one silently)."""

    def construct_mapping(self, node, deep=False):
        first_line: dict[Any, int] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            line = key_node.start_mark.line + 1
            if key in first_line:
                raise _DuplicateKey(f"key {key!r} is given twice (lines {first_line[key]} and {line})")
            first_line[key] = line
        return super().construct_mapping(node, deep=deep)


def read_yaml(path: Path | str) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=_UniqueKeyLoader) or {}
    except _DuplicateKey as e:
        raise ConfigError(f"config file {path}: {e}") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {path} is not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping of sections, got {type(data).__name__}")
    return data


def _model_at(model: type[BaseModel], path: Sequence[Any]) -> type[BaseModel] | None:
    """The pydantic model class of the config section at ``path`` (field names), or None if not a model."""
    for part in path:
        field = model.model_fields.get(str(part)) if isinstance(part, str) else None
        if field is None:
            return None
        candidates = [field.annotation, *typing.get_args(field.annotation)]  # X, or the members of X | None
        model = next((c for c in candidates if isinstance(c, type) and issubclass(c, BaseModel)), None)
        if model is None:
            return None
    return model


def did_you_mean(model: type[BaseModel], loc: Sequence[Any]) -> str:
    """`` (did you mean 'top_k'?)`` for an unknown field at ``loc`` close to a real one, else ""."""
    parent = _model_at(model, loc[:-1])
    if parent is None or not loc:
        return ""
    close = difflib.get_close_matches(str(loc[-1]), list(parent.model_fields), n=1, cutoff=0.6)
    return f" (did you mean {'.'.join([*map(str, loc[:-1]), close[0]])!r}?)" if close else ""


def _leaf_paths(tree: Any, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Dotted paths of a config tree's values (a mapping's path when it is empty)."""
    if not isinstance(tree, dict) or not tree:
        return [prefix]
    return [leaf for k, v in tree.items() for leaf in _leaf_paths(v, (*prefix, str(k)))]


def _origin_of(origins: Sequence[tuple[tuple[str, ...], str]], loc: Sequence[Any]) -> str:
    """Which input set the field at ``loc``: the last override or file whose path is on ``loc``'s branch
    (``predict.topk=2`` for ``predict.topk``, and for a check of the whole ``predict`` section), else ""."""
    loc = tuple(str(p) for p in loc)
    for path, origin in reversed(origins):
        n = min(len(path), len(loc))
        if path[:n] == loc[:n]:
            return origin
    return ""


def format_validation_error(err: ValidationError, source: str = "", model: type[BaseModel] | None = None,
                            origins: Sequence[tuple[tuple[str, ...], str]] = ()) -> str:
    """One line per invalid field. With ``origins`` (path -> "override k=v" or a file, in the order applied)
    each line names the input that set the field, not every file that was read."""
    lines, blamed = [], []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "<root>"
        shown = "input" in e and not isinstance(e["input"], dict) and f"got {e['input']}" not in e["msg"]
        got = f" (got {e['input']!r})" if shown else ""
        hint = did_you_mean(model, e["loc"]) if model is not None and e["type"] == "extra_forbidden" else ""
        lines.append(f"{loc}: {e['msg']}{got}{hint}")
        blamed.append(_origin_of(origins, e["loc"]) if origins else "")
    if origins:
        if len(lines) == 1:
            return f"invalid {blamed[0] or 'config (defaults)'}: {lines[0]}"
        lines = [f"{line} ({origin})" if origin else line for line, origin in zip(lines, blamed)]
        return f"invalid config ({len(lines)} fields):\n  " + "\n  ".join(lines)
    where = f" in {source}" if source else ""
    if len(lines) == 1:  # the usual case: one line naming the field
        return f"invalid config{where}: {lines[0]}"
    return f"invalid config{where} ({len(lines)} fields):\n  " + "\n  ".join(lines)


def _accepts(annotation: Any, kinds: tuple[type, ...]) -> bool:
    """Whether a field annotation (through Optional / Union / Annotated / Literal) admits one of ``kinds``."""
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        return _accepts(typing.get_args(annotation)[0], kinds)
    if origin in (typing.Union, types.UnionType):
        return any(_accepts(a, kinds) for a in typing.get_args(annotation))
    if origin is Literal:
        return any(isinstance(v, kinds) for v in typing.get_args(annotation))
    return isinstance(annotation, type) and issubclass(annotation, kinds)


def _booleans_for_numbers(model: type[BaseModel], tree: Any, prefix: str = "") -> list[str]:
    """Dotted fields that got ``true``/``false`` where the model wants a number (pydantic would take 1 / 0)."""
    if not isinstance(tree, dict):
        return []
    bad = []
    for name, field in model.model_fields.items():
        if name not in tree:
            continue
        value, where, annotation = tree[name], f"{prefix}{name}", field.annotation
        if isinstance(value, bool):
            if _accepts(annotation, (int, float)) and not _accepts(annotation, (bool,)):
                bad.append(f"{where}: expected a number, got {str(value).lower()}")
        elif isinstance(value, dict):
            nested = [a for a in (annotation, *typing.get_args(annotation))
                      if isinstance(a, type) and issubclass(a, BaseModel)]
            if nested:
                bad.extend(_booleans_for_numbers(nested[0], value, where + "."))
    return bad


def load_config(
    model: type[M],
    files: Iterable[Path | str] = (),
    overrides: Iterable[str] = (),
) -> M:
    """Build and validate ``model`` from its defaults, then each YAML file, then the overrides.

    Raises:
        ConfigError: unknown field, bad value, unreadable file; the message names the field.
    """
    tree: dict[str, Any] = {}
    sources = []
    origins: list[tuple[tuple[str, ...], str]] = []  # what set each path, in the order applied (errors blame it)
    for f in files:
        data = read_yaml(f)
        tree = deep_merge(tree, data)
        sources.append(str(f))
        origins.extend((leaf, f"config in {f}") for leaf in _leaf_paths(data))
    for o in overrides:
        path, value = parse_override(o)
        _set_path(tree, path, value)
        sources.append("overrides")
        origins.append((tuple(path), f"override {o}"))
    if bad := _booleans_for_numbers(model, tree):  # each "dotted.field: expected a number, got true"
        blamed = [_origin_of(origins, b.partition(":")[0].split(".")) or "config" for b in bad]
        if len(bad) == 1:
            raise ConfigError(f"invalid {blamed[0]}: {bad[0]}")
        raise ConfigError("invalid config: " + "; ".join(f"{b} ({o})" for b, o in zip(bad, blamed)))
    try:
        return model.model_validate(tree)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, ", ".join(dict.fromkeys(sources)), model, origins)) from None


def dump_yaml(cfg: BaseModel) -> str:
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)

"""Loading a typed pipeline config: class defaults ← YAML files ← ``key=value`` overrides.

A file replaces the fields it names, section by section, on top of each section's class defaults; a
section no file names keeps the pipeline model's own default for it. A tree under the files (``base``)
is merged first: ``PipelineDefinition.load_config`` gives the model's defaults when no file is named, so
that ``predict.top_k=1`` changes one field and keeps the rest of the default predict section
(kept_lib/config.py: the embedded demo's values; docs/configs.md).

Every value is validated by the pydantic model before any stage runs; an error names the dotted field
and the reason (``ConfigError: encoder.epochs: Input should be greater than 0 (got -1)``). Stricter than
pydantic's defaults: a key given twice in one YAML mapping, a boolean for a number field (``epochs: true``
would be 1) and an override with an empty key segment (``encoder..epochs=3``) are errors.

A config file may come from anyone (docs/contracts.md, "Security"), so parsing is bounded: the file's size,
its encoding (UTF-8), how deep it nests and how many values it holds once every alias is expanded (a
"billion laughs" document is refused while it is still a few hundred nodes), and how much of any value
an error message echoes.
"""

from __future__ import annotations

import copy
import difflib
import reprlib
import types
import typing
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

M = TypeVar("M", bound=BaseModel)


class ConfigError(ValueError):
    """A config file or override is invalid; the message names the field and the reason."""


#: Largest config file read (the shipped configs are a few kB).
MAX_CONFIG_BYTES = 1_000_000
#: Deepest nesting of a config document, aliases included (the config tree is 4 levels deep).
MAX_YAML_DEPTH = 64
#: Most values (scalars, lists, mappings) a config document may expand to through its aliases.
MAX_YAML_NODES = 100_000
#: Longest line of a config error, and how a value is echoed in it (bounded, never the whole input).
MAX_ERROR_LINE = 400
#: Most invalid fields a config error lists (one line each); the rest are counted.
MAX_ERROR_FIELDS = 10
_ECHO = reprlib.Repr()
_ECHO.maxlevel, _ECHO.maxlist, _ECHO.maxtuple, _ECHO.maxdict, _ECHO.maxset = 3, 6, 6, 6, 6
_ECHO.maxstring = _ECHO.maxother = _ECHO.maxlong = 120


def shown(value: Any) -> str:
    """``repr(value)`` cut short (nesting, items, characters), for values echoed in an error message."""
    return _ECHO.repr(value)


def _one_line(text: str, limit: int = MAX_ERROR_LINE) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


class _Unbounded(yaml.YAMLError):
    """A document over one of the parsing bounds (nesting, alias expansion)."""


def _expanded_size(node: yaml.Node, depth: int, memo: dict[int, tuple[int, int]]) -> tuple[int, int]:
    """(values, height) of ``node`` with every alias expanded; each distinct node is visited once, so a
    document that expands to billions of values costs no more than its own size to refuse."""
    if depth > MAX_YAML_DEPTH:
        raise _Unbounded(f"nests deeper than {MAX_YAML_DEPTH} levels (aliases included)")
    known = memo.get(id(node))
    if known is not None:
        if depth + known[1] > MAX_YAML_DEPTH:
            raise _Unbounded(f"nests deeper than {MAX_YAML_DEPTH} levels (aliases included)")
        return known
    if isinstance(node, yaml.MappingNode):
        children = [n for pair in node.value for n in pair]
    elif isinstance(node, yaml.SequenceNode):
        children = node.value
    else:
        children = []
    size, height = 1, 0
    for child in children:
        child_size, child_height = _expanded_size(child, depth + 1, memo)
        size, height = size + child_size, max(height, child_height + 1)
        if size > MAX_YAML_NODES:
            raise _Unbounded(f"expands to more than {MAX_YAML_NODES:,} values through its aliases "
                             "(a 'billion laughs' document?)")
    memo[id(node)] = (size, height)
    return size, height


class _BoundedLoader(yaml.SafeLoader):
    """SafeLoader that refuses a document nesting deeper than MAX_YAML_DEPTH (while composing, before
    Python's recursion limit) or expanding to more than MAX_YAML_NODES values through aliases."""

    def __init__(self, stream):
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent, index):
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                mark = self.peek_event().start_mark
                raise _Unbounded(f"nests deeper than {MAX_YAML_DEPTH} levels (line {mark.line + 1}, "
                                 f"column {mark.column + 1})")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def get_single_node(self):
        node = super().get_single_node()
        if node is not None:
            _expanded_size(node, 1, {})
        return node


def _yaml_problem(e: yaml.YAMLError) -> str:
    """One line for a YAML error: what is wrong and where (PyYAML's own text spans several lines)."""
    if isinstance(e, yaml.MarkedYAMLError) and e.problem:
        mark = e.problem_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        context = f"{e.context}, " if e.context else ""
        return _one_line(f"{context}{e.problem}{where}")
    return _one_line(str(e))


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
        value = yaml.load(raw, Loader=_BoundedLoader) if raw.strip() else ""
    except (yaml.YAMLError, RecursionError) as e:
        problem = _yaml_problem(e) if isinstance(e, yaml.YAMLError) else "it nests too deep"
        raise ConfigError(f"override {_one_line(repr(text), 120)}: the value is not valid YAML ({problem})") from None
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


class _UniqueKeyLoader(_BoundedLoader):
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
    """A YAML config file's mapping of sections, parsed within the bounds of the module docstring.

    Raises:
        ConfigError: the file is missing, not a regular file, over MAX_CONFIG_BYTES, not UTF-8, not valid
            YAML, over a nesting or alias-expansion bound, gives a key twice, or is not a mapping.
    """
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"config file {path} does not exist")
    if not path.is_file():
        raise ConfigError(f"config file {path} is not a regular file")
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as e:
        raise ConfigError(f"config file {path} cannot be read ({e.strerror})") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"config file {path} is larger than {MAX_CONFIG_BYTES:,} bytes; a config is a few kB")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"config file {path} is not UTF-8 text (byte 0x{raw[e.start]:02x} at offset {e.start}); "
                          "save it as UTF-8") from None
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader) or {}
    except _DuplicateKey as e:
        raise ConfigError(f"config file {path}: {_one_line(e)}") from None
    except _Unbounded as e:
        raise ConfigError(f"config file {path} {e}") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {path} is not valid YAML: {_yaml_problem(e)}") from None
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
        echo = "input" in e and not isinstance(e["input"], dict) and "got " not in e["msg"]
        got = f" (got {shown(e['input'])})" if echo else ""
        hint = did_you_mean(model, e["loc"]) if model is not None and e["type"] == "extra_forbidden" else ""
        lines.append(_one_line(f"{loc}: {e['msg']}{got}{hint}"))
        blamed.append(_origin_of(origins, e["loc"]) if origins else "")
    total = len(lines)
    if total > MAX_ERROR_FIELDS:  # a hostile file with thousands of bad keys: the first few, then a count
        lines, blamed = lines[:MAX_ERROR_FIELDS], blamed[:MAX_ERROR_FIELDS]
        lines[-1] += f"; ... and {total - MAX_ERROR_FIELDS} more"
    if origins:
        if len(lines) == 1:
            return f"invalid {blamed[0] or 'config (defaults)'}: {lines[0]}"
        lines = [f"{line} ({origin})" if origin else line for line, origin in zip(lines, blamed)]
        return f"invalid config ({total} fields):\n  " + "\n  ".join(lines)
    where = f" in {source}" if source else ""
    if len(lines) == 1:  # the usual case: one line naming the field
        return f"invalid config{where}: {lines[0]}"
    return f"invalid config{where} ({total} fields):\n  " + "\n  ".join(lines)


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
    base: dict[str, Any] | None = None,
) -> M:
    """Build and validate ``model`` from its defaults, then ``base``, each YAML file, then the overrides.

    Args:
        base: a config tree under the files, e.g. the defaults' own dump (``model().model_dump(mode="json")``),
            so that the overrides change single fields of the default sections rather than sections rebuilt
            from their classes. None: nothing.

    Raises:
        ConfigError: unknown field, bad value, unreadable file; the message names the field.
    """
    tree: dict[str, Any] = copy.deepcopy(base) if base else {}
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

"""``kept_flow``: Prefect's ``@flow`` for the pipeline's flows, whose parameters are JSON values already.

Prefect serializes a flow run's parameters with FastAPI's ``jsonable_encoder``, and importing FastAPI costs
0.1-0.3 s of every `kept run` on 2 cores (measured interleaved: one-stage recompute with a server, median
2.66 s with it, 2.39 s without). The pipeline's flows take strings, lists of strings, booleans and None,
whose JSON form is themselves: ``JsonParameterFlow`` sends those as they are and leaves anything else to
Prefect's encoder.
"""

from __future__ import annotations

from typing import Any, Callable

from prefect import Flow


def _is_json(value: Any, depth: int = 0) -> bool:
    if value is None or isinstance(value, (bool, int, float, str)):
        return True
    if depth > 8:
        return False
    if isinstance(value, list):
        return all(_is_json(v, depth + 1) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _is_json(v, depth + 1) for k, v in value.items())
    return False


class JsonParameterFlow(Flow):
    """A Prefect flow whose JSON-valued parameters are serialized as they are (see the module docstring)."""

    def serialize_parameters(self, parameters: dict[str, Any]) -> dict[str, Any]:
        if all(_is_json(v) for v in parameters.values()):
            return dict(parameters)
        return super().serialize_parameters(parameters)


def kept_flow(fn: Callable | None = None, **options: Any):
    """``@kept_flow(name=..., ...)`` or ``kept_flow(fn, name=...)``: Prefect's ``flow`` with that class."""
    if fn is None:
        return lambda f: JsonParameterFlow(f, **options)
    return JsonParameterFlow(fn, **options)

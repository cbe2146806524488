"""Scene-level splits and clip extraction: the ``split`` and ``clips`` stages (docs/data.md).

Public API (imported lazily, so that ``kept_lib.clips.config`` stays a pydantic-only import):

- ``run_split_stage``, ``run_clips_stage``: the stage adapters (stage.py)
- ``make_split``, ``split_scenes``, ``check_split_leaks``, ``read_split`` (split.py)
- ``extract_clips``, ``write_clips`` (extract.py); ``extract_clips_sharded`` (sharding.py)
- ``read_clips``, ``read_eval_agents``, ``read_vqa_objects``, ``stack_column`` (schema.py)
"""

from __future__ import annotations

from typing import Any

_EXPORTS = {
    "run_split_stage": "stage",
    "make_split": "split",
    "split_scenes": "split",
    "check_split_leaks": "split",
    "read_split": "split",
    "SplitLeakError": "split",
    "run_clips_stage": "stage",
    "extract_clips": "extract",
    "write_clips": "extract",
    "extract_clips_sharded": "sharding",
    "read_clips": "schema",
    "read_eval_agents": "schema",
    "read_vqa_objects": "schema",
    "stack_column": "schema",
    "SCHEMA_VERSION": "schema",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f"kept_lib.clips.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'kept_lib.clips' has no attribute {name!r}")

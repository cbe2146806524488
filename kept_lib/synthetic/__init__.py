"""The embedded synthetic driving world, written as a nuScenes dataroot (see docs/synthetic_world.md).

``generate_world`` is imported lazily so that ``kept_lib.synthetic.config`` stays a pydantic-only import.
"""

from __future__ import annotations

from typing import Any

from kept_lib.synthetic.config import SyntheticWorldConfig

__all__ = ["SyntheticWorldConfig", "generate_world", "WORLD_JSON"]


def __getattr__(name: str) -> Any:
    if name in ("generate_world", "WORLD_JSON"):
        from kept_lib.synthetic import world

        return getattr(world, name)
    raise AttributeError(f"module 'kept_lib.synthetic' has no attribute {name!r}")

"""The nuScenes schema pieces that do not depend on a scene: tokens, attributes, visibility, sensors, and
the writer of the 13 table files (their names and the categories are ``kept_lib.dataset.constants``')."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from kept_lib.dataset.constants import CATEGORIES, TABLE_NAMES

ATTRIBUTES = {
    "vehicle.moving": "Vehicle is moving.",
    "vehicle.stopped": "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move.",
    "vehicle.parked": "Vehicle is stationary (usually for longer duration) with no immediate intent to move.",
    "cycle.with_rider": "There is a rider on the bicycle or motorcycle.",
    "cycle.without_rider": "There is NO rider on the bicycle or motorcycle.",
    "pedestrian.sitting_lying_down": "The human is sitting or lying down.",
    "pedestrian.standing": "The human is standing.",
    "pedestrian.moving": "The human is moving.",
}

# nuScenes' visibility tokens are the strings "1".."4".
VISIBILITY = [
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
]


def make_token(*parts: Any) -> str:
    """A 32-hex-digit token (nuScenes style), a pure function of its parts."""
    return hashlib.md5("/".join(str(p) for p in parts).encode("utf-8")).hexdigest()


def visibility_token(fraction: float) -> str:
    """The visibility token for a visible fraction in [0, 1]."""
    if fraction < 0.4:
        return "1"
    if fraction < 0.6:
        return "2"
    if fraction < 0.8:
        return "3"
    return "4"


def static_tables(seed: int, channels: list[tuple[str, str]]) -> dict[str, list[dict]]:
    """category, attribute, visibility and sensor tables. ``channels``: (channel, modality) pairs."""
    return {
        "category": [{"token": make_token(seed, "category", name), "name": name, "description": desc}
                     for name, desc in CATEGORIES.items()],
        "attribute": [{"token": make_token(seed, "attribute", name), "name": name, "description": desc}
                      for name, desc in ATTRIBUTES.items()],
        "visibility": [{"token": tok, "level": level, "description": desc} for tok, level, desc in VISIBILITY],
        "sensor": [{"token": make_token(seed, "sensor", ch), "channel": ch, "modality": modality}
                   for ch, modality in channels],
    }


def write_tables(table_dir: Path, tables: dict[str, list[dict]]) -> dict[str, int]:
    """Write each table as ``<table_dir>/<name>.json``; returns the record count per table."""
    table_dir.mkdir(parents=True, exist_ok=True)
    counts = {}
    for name in TABLE_NAMES:
        records = tables[name]
        with open(table_dir / f"{name}.json", "w", encoding="utf-8") as f:
            # one record per line keeps the files greppable; the C encoder keeps large worlds fast
            f.write("[\n")
            f.write(",\n".join(json.dumps(r, separators=(",", ":")) for r in records))
            f.write("\n]\n")
        counts[name] = len(records)
    return counts

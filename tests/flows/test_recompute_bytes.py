"""Same key, same bytes (issue 33 point 1): recomputing every stage of the smoke world with ``--force``, in a
new process (its own string-hash seed, its own thread timing), writes every content file byte for byte."""

from __future__ import annotations

import json

import pytest
from _smoke import STAGES, kept, last_run

pytestmark = [pytest.mark.slow, pytest.mark.prefect]


def _content_files(store) -> dict[tuple[str, str], dict[str, str]]:
    """(stage, key) -> {path: sha256} of every file the artifact's manifest lists (the manifest itself is not content)."""
    out = {}
    for manifest in store.glob("*/*/manifest.json"):
        m = json.loads(manifest.read_text())
        out[(m["stage"], m["key"])] = {path: entry["sha256"] for path, entry in m["files"].items()}
    return out


def test_forcing_every_stage_rewrites_the_same_bytes(store_copy, prefect_home):
    before = _content_files(store_copy)
    # one process forces all stages: each rebuilds on its parents' rebuilt folders, so a difference anywhere
    # would also reach every descendant's inputs
    kept(store_copy, prefect_home, "run", *(arg for stage in STAGES for arg in ("--force", stage)))
    assert {stage: r["status"] for stage, r in last_run(store_copy).items()} == {stage: "forced" for stage in STAGES}
    after = _content_files(store_copy)
    assert after.keys() == before.keys()
    changed = {f"{stage}/{key[:12]}/{path}" for (stage, key), files in after.items()
               for path, sha in files.items() if before[(stage, key)].get(path) != sha}
    assert not changed
    assert all(after[k].keys() == before[k].keys() for k in before)
    assert sum(len(files) for files in after.values()) > 100  # every stage's files, not an empty listing

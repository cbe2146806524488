"""A whole smoke store copied elsewhere keeps working (issue 37 point 8): its manifests name no path of the
folder it was made in, and `kept run`, `verify` and `show` work from the copy, recomputing nothing."""

from __future__ import annotations

import json
import shutil

import pytest
from _smoke import STAGES, kept, statuses

pytestmark = [pytest.mark.slow, pytest.mark.prefect]


def test_a_copied_store_runs_verifies_and_shows_from_the_copy(full_store, prefect_home, tmp_path):
    copy = tmp_path / "moved" / "store"
    shutil.copytree(full_store, copy, ignore=shutil.ignore_patterns("_prefect", "_runs", ".locks"))
    with_checkpoints = 0
    for manifest in copy.glob("*/*/manifest.json"):
        text = manifest.read_text()
        assert str(full_store) not in text, manifest  # e.g. a trainer's checkpoint_dir
        checkpoint_dir = json.loads(text)["summary"].get("checkpoint_dir")
        assert checkpoint_dir in (None, f"_checkpoints/{manifest.parent.parent.name}/{manifest.parent.name}")
        with_checkpoints += checkpoint_dir is not None
    assert with_checkpoints >= 4  # pretrain and Stages A-C name theirs
    kept(copy, prefect_home, "run")
    assert statuses(copy) == {stage: "reused" for stage in STAGES}
    verified = kept(copy, prefect_home, "verify")
    assert verified.stdout.count(" ok") == len(list(copy.glob("*/*/manifest.json"))) and str(full_store) not in verified.stdout
    shown = kept(copy, prefect_home, "show", "evaluate")
    assert f"report     {copy}" in shown.stdout and str(full_store) not in shown.stdout

"""A whole smoke store copied elsewhere keeps working (issue 37 point 8): its manifests name no path of the
folder it was made in, the copy plans what the original plans, and `kept run`, `verify` and `show` work
from the copy, reusing every stored artifact."""

from __future__ import annotations

import json
import shutil

import pytest
from _smoke import kept, last_run, statuses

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
    # The copy plans exactly what the original does (same keys, same "stored"): planned side by side, so a
    # code edit between the session's smoke run and now moves both alike.
    plans = [json.loads(kept(store, prefect_home, "plan", "--json").stdout)["stages"] for store in (full_store, copy)]
    assert [(s["stage"], s["key"], s["state"]) for s in plans[1]] == [(s["stage"], s["key"], s["state"]) for s in plans[0]]
    stored = {s["stage"] for s in plans[1] if s["state"] == "stored"}
    assert stored, plans[1]
    evaluate = last_run(full_store)["evaluate"]["key"]
    aside = full_store.with_name(full_store.name + "-aside")
    full_store.rename(aside)  # the folder the store was made in is gone while the copy works
    try:
        kept(copy, prefect_home, "run")
        assert {stage for stage, status in statuses(copy).items() if status == "reused"} >= stored
        verified = kept(copy, prefect_home, "verify")
        assert " DAMAGED" not in verified.stdout and str(full_store) not in verified.stdout
        shown = kept(copy, prefect_home, "show", f"evaluate/{evaluate}")
        assert f"report     {copy / 'evaluate' / evaluate}" in shown.stdout and str(full_store) not in shown.stdout
    finally:
        aside.rename(full_store)

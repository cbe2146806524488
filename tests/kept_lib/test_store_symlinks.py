"""A store may come from anyone: a symlink planted in it never redirects a write, and an artifact folder that is
a link is refused, never served (issue 36, point 1). Each test plants a link, runs the store, and checks that
the file or folder the link names is untouched."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from kept_lib.engine.lineage import RUNS_DIR, RunRecord
from kept_lib.engine.store import ArtifactStore, StoreError
from kept_lib.engine.store_files import write_json_atomic

FIELDS = {"parents": {}, "config": {"a": 1}, "code_version": "abc", "code_modules": [], "entry": "m:f"}
VICTIM_TEXT = "the user's own file\n"


def _build(out: Path, ckpt: Path) -> dict:
    (out / "data.txt").write_text("hello")
    return {}


@pytest.fixture
def victim(tmp_path) -> Path:
    """A file outside the store that a planted link points at."""
    path = tmp_path / "outside" / "victim.txt"
    path.parent.mkdir()
    path.write_text(VICTIM_TEXT)
    return path


def _store(tmp_path) -> ArtifactStore:
    return ArtifactStore(tmp_path / "store")


def test_lock_file_symlink_is_refused_and_its_target_untouched(tmp_path, victim):
    store = _store(tmp_path)
    locks = store.root / "s" / ".locks"
    locks.mkdir(parents=True)
    (locks / "k.lock").symlink_to(victim)
    with pytest.raises(StoreError, match=r"k\.lock is a symlink"):
        store.compute("s", "k", _build, FIELDS)
    assert victim.read_text() == VICTIM_TEXT
    assert not (store.root / "s" / "k").exists()


def test_dangling_lock_symlink_does_not_create_its_target(tmp_path):
    store = _store(tmp_path)
    target = tmp_path / "outside" / "created-by-kept.txt"
    target.parent.mkdir()
    locks = store.root / "s" / ".locks"
    locks.mkdir(parents=True)
    (locks / "k.lock").symlink_to(target)
    with pytest.raises(StoreError, match="symlink"):
        store.compute("s", "k", _build, FIELDS)
    assert not target.exists()


@pytest.mark.parametrize("planted", [("s", ".locks"), ("s", ".tmp"), ("_checkpoints",), ("_checkpoints", "s"),
                                     ("_checkpoints", "s", "k")])
def test_symlinked_store_folder_is_never_written_through(tmp_path, planted):
    store = _store(tmp_path)
    outside = tmp_path / "outside-dir"
    outside.mkdir()
    link = store.root.joinpath(*planted)
    link.parent.mkdir(parents=True, exist_ok=True)
    link.symlink_to(outside, target_is_directory=True)
    with pytest.raises(StoreError, match="is a symlink or not a folder"):
        store.compute("s", "k", _build, FIELDS)
    assert list(outside.iterdir()) == []


def test_symlinked_damaged_folder_is_not_moved_into(tmp_path):
    store = _store(tmp_path)
    view, _ = store.compute("s", "k", _build, FIELDS)
    (view.path / "manifest.json").write_text("{}")  # damaged: the next get() moves it aside
    outside = tmp_path / "outside-dir"
    outside.mkdir()
    (store.root / "s" / ".damaged").symlink_to(outside, target_is_directory=True)
    with pytest.raises(StoreError, match="is a symlink or not a folder"):
        store.get("s", "k")
    assert list(outside.iterdir()) == []


def test_artifact_folder_symlinked_out_of_the_store_is_refused_not_served(tmp_path):
    store = _store(tmp_path)
    view, _ = store.compute("s", "k", _build, FIELDS)
    elsewhere = tmp_path / "elsewhere-k"
    shutil.copytree(view.path, elsewhere)  # a whole, well-formed artifact, but outside the store
    shutil.rmtree(view.path)
    view.path.symlink_to(elsewhere, target_is_directory=True)

    damage = store.check("s", "k")
    assert damage is not None and "symlink" in damage.reason
    problems = dict(store.verify("s", "k"))[view.path]
    assert any("symlink" in p for p in problems)

    assert store.get("s", "k") is None  # refused: the link is moved aside, never its target
    assert (elsewhere / "data.txt").read_text() == "hello"
    assert not os.path.lexists(view.path)
    view2, status = store.compute("s", "k", _build, FIELDS)
    assert status == "computed" and not view2.path.is_symlink() and view2.path.is_dir()


def test_symlinked_stage_folder_is_refused(tmp_path):
    store = _store(tmp_path)
    other = ArtifactStore(tmp_path / "other")
    other.compute("s", "k", _build, FIELDS)
    store.root.mkdir()
    (store.root / "s").symlink_to(other.root / "s", target_is_directory=True)
    damage = store.check("s", "k")
    assert damage is not None and "symlink" in damage.reason
    with pytest.raises(StoreError, match="symlink"):
        store.compute("s", "k", _build, FIELDS)


def test_symlinked_runs_folder_gets_no_record(tmp_path):
    store = _store(tmp_path)
    outside = tmp_path / "outside-dir"
    outside.mkdir()
    store.root.mkdir()
    (store.root / RUNS_DIR).symlink_to(outside, target_is_directory=True)
    record = RunRecord(store=store, run_id="r1")
    record.save()
    assert record.unwritable and list(outside.iterdir()) == []


def test_write_json_atomic_replaces_a_link_instead_of_writing_through_it(tmp_path, victim):
    link = tmp_path / "latest.json"
    link.symlink_to(victim)
    write_json_atomic(link, {"a": 1})
    assert victim.read_text() == VICTIM_TEXT
    assert not link.is_symlink() and '"a": 1' in link.read_text()


@pytest.mark.parametrize("plant", ["symlink", "fifo", "huge", "deep"])
def test_a_hostile_manifest_or_run_record_never_hangs_or_crashes_the_reader(tmp_path, victim, plant):
    """A manifest or run record that is a link, a FIFO (opening it for reading would block forever), too large or
    nested past the recursion limit is damage (the manifest) or skipped (the record), never a hang or a traceback."""
    from kept_lib.engine.lineage import read_run
    from kept_lib.engine.store_files import MAX_STORE_JSON_BYTES

    store = _store(tmp_path)
    view, _ = store.compute("s", "k", _build, FIELDS)
    targets = [view.path / "manifest.json", store.root / RUNS_DIR / "r.json"]
    targets[1].parent.mkdir(exist_ok=True)
    for path in targets:
        path.unlink(missing_ok=True)
        if plant == "symlink":
            path.symlink_to(victim)
        elif plant == "fifo":
            os.mkfifo(path)
        elif plant == "huge":
            path.write_text('{"a": "' + "x" * MAX_STORE_JSON_BYTES + '"}')  # valid JSON, one byte too many
        else:
            path.write_text("[" * 100_000 + "]" * 100_000)
    damage = store.check("s", "k")
    assert damage is not None and "manifest.json" in damage.reason
    assert read_run(targets[1]) is None

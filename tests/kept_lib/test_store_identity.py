"""The store's id file (issue 35, point 6): written once, read the careful way, compared in one line."""

import json
import os

import pytest

from kept_lib.engine.store_errors import StoreError
from kept_lib.engine.store_identity import (MAX_ID_BYTES, STORE_ID_FILE, ensure_store_id, read_store_id,
                                            store_mismatch)


def test_the_id_is_written_once_and_then_read(tmp_path):
    root = tmp_path / "store"
    assert read_store_id(root) is None
    first = ensure_store_id(root)
    assert len(first) == 32 and ensure_store_id(root) == first == read_store_id(root)
    data = json.loads((root / STORE_ID_FILE).read_text())
    assert data["store_id"] == first and data["host"] and data["created"]
    assert [p.name for p in root.iterdir()] == [STORE_ID_FILE]  # no temporary file left behind


def test_an_id_another_process_wrote_first_is_kept(tmp_path, monkeypatch):
    """Two triggers on a fresh store race: the second link fails and both use the first id."""
    import kept_lib.engine.store_identity as identity

    root = tmp_path / "store"
    root.mkdir()
    real_read = identity.read_store_id
    calls = []

    def read_then_lose_the_race(r):
        calls.append(r)
        if len(calls) == 1:  # what the first check saw: no id yet; meanwhile another process writes one
            (root / STORE_ID_FILE).write_text(json.dumps({"store_id": "a" * 32}))
            return None
        return real_read(r)

    monkeypatch.setattr(identity, "read_store_id", read_then_lose_the_race)
    assert identity.ensure_store_id(root) == "a" * 32


def test_a_link_planted_at_the_id_is_refused_and_its_target_untouched(tmp_path):
    root = tmp_path / "store"
    root.mkdir()
    target = tmp_path / "elsewhere.json"
    target.write_text(json.dumps({"store_id": "b" * 32}))
    (root / STORE_ID_FILE).symlink_to(target)
    with pytest.raises(StoreError, match=r"_store_id.json: cannot read the store's id \(a symlink\)"):
        read_store_id(root)
    with pytest.raises(StoreError, match="a symlink"):
        ensure_store_id(root)
    assert json.loads(target.read_text()) == {"store_id": "b" * 32}
    dangling = tmp_path / "store2"
    dangling.mkdir()
    (dangling / STORE_ID_FILE).symlink_to(tmp_path / "missing.json")
    with pytest.raises(StoreError, match="a symlink"):
        ensure_store_id(dangling)
    assert not (tmp_path / "missing.json").exists()


@pytest.mark.parametrize("content, problem", [
    ("x" * (MAX_ID_BYTES + 1), f"over {MAX_ID_BYTES} bytes"),
    ("not json", "not a store id file"),
    (json.dumps(["a" * 32]), "field store_id is not 32 hex digits"),
    (json.dumps({"store_id": "../../etc"}), "field store_id is not 32 hex digits"),
])
def test_a_damaged_id_file_is_one_line_naming_it(tmp_path, content, problem):
    (tmp_path / STORE_ID_FILE).write_text(content)
    with pytest.raises(StoreError) as e:
        read_store_id(tmp_path)
    assert problem in str(e.value) and STORE_ID_FILE in str(e.value) and "\n" not in str(e.value)


def test_a_fifo_at_the_id_does_not_hang_the_reader(tmp_path):
    os.mkfifo(tmp_path / STORE_ID_FILE)
    with pytest.raises(StoreError, match="cannot read the store's id"):
        read_store_id(tmp_path)


def test_mismatch_names_the_store_how_it_was_chosen_and_both_ids(tmp_path):
    mine = ensure_store_id(tmp_path / "a")
    other = ensure_store_id(tmp_path / "b")
    assert store_mismatch(tmp_path / "a", mine, "$KEPT_ARTIFACTS") == ""
    problem = store_mismatch(tmp_path / "b", mine, "$KEPT_ARTIFACTS on worker w1")
    assert f"{tmp_path / 'b'} ($KEPT_ARTIFACTS on worker w1) holds store id {other[:12]}, not {mine[:12]}" in problem
    fresh = store_mismatch(tmp_path / "fresh", mine, "the root the trigger sent")
    assert f"has no {STORE_ID_FILE}, not {mine[:12]}" in fresh
    assert not (tmp_path / "fresh").exists()  # checking never creates the store

"""A consistent forgery (a file edited and its size and sha256 updated in the manifest) fails ``verify``; an edit
upstream breaks the digest a child recorded; reuse refuses a manifest that records other inputs than its key's
(issue 36, point 2)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from kept_lib.engine import signing
from kept_lib.engine.lineage import RunRecord, lineage_tree
from kept_lib.engine.artifact_keys import artifact_key, files_digest
from kept_lib.engine.store import ArtifactStore


def _build(text: str):
    def build(out: Path, ckpt: Path) -> dict:
        (out / "table.md").write_text(text)
        return {}

    return build


def _fields(stage: str, parents: dict[str, str], config: dict | None = None) -> tuple[str, dict]:
    config = config or {"a": 1}
    key = artifact_key(stage, "v1", config, parents)
    return key, {"parents": parents, "config": config, "code_version": "v1", "code_modules": [], "entry": "m:f"}


def _forge(folder: Path, rel: str, text: str, refresh_digest: bool) -> None:
    """Edit ``rel`` and make the manifest consistent with it, as anyone who can write the store can."""
    (folder / rel).write_text(text)
    m = json.loads((folder / "manifest.json").read_text())
    m["files"][rel] = {"size": len(text.encode()), "sha256": hashlib.sha256(text.encode()).hexdigest()}
    if refresh_digest:
        m["files_digest"] = files_digest(m["files"])
    (folder / "manifest.json").write_text(json.dumps(m))


def _problems(store: ArtifactStore, stage: str, key: str) -> list[str]:
    return dict(store.verify(stage, key))[store.path_for(stage, key)]


def test_a_fresh_artifact_verifies_and_is_signed(tmp_path):
    store = ArtifactStore(tmp_path)
    key, fields = _fields("evaluate", {})
    view, _ = store.compute("evaluate", key, _build("L2 3.25"), fields)
    assert view.manifest["signature"]["key_id"] == signing.key_id(signing.signing_key())
    assert view.manifest["files_digest"] == files_digest(view.manifest["files"])
    assert _problems(store, "evaluate", key) == []
    assert store.trust_problem("evaluate", key) == ""


def test_a_consistent_forgery_of_a_leaf_fails_verify_and_show(tmp_path):
    store = ArtifactStore(tmp_path)
    key, fields = _fields("evaluate", {})
    view, _ = store.compute("evaluate", key, _build("L2 3.25"), fields)
    _forge(view.path, "table.md", "L2 0.01", refresh_digest=True)
    assert store.check("evaluate", key, deep=True) is None  # sizes and hashes agree: only the signature can tell
    problems = _problems(store, "evaluate", key)
    assert any("signature does not match" in p for p in problems)
    assert "edited" in store.trust_problem("evaluate", key)


def test_a_forgery_that_forgets_the_files_digest_is_damage_at_reuse(tmp_path):
    store = ArtifactStore(tmp_path)
    key, fields = _fields("evaluate", {})
    view, _ = store.compute("evaluate", key, _build("L2 3.25"), fields)
    _forge(view.path, "table.md", "L2 0.01", refresh_digest=False)
    damage = store.check("evaluate", key)
    assert damage is not None and "files_digest" in damage.reason
    _, status = store.compute("evaluate", key, _build("L2 3.25"), fields)
    assert status == "repaired" and (store.path_for("evaluate", key) / "table.md").read_text() == "L2 3.25"


def test_an_unsigned_or_foreign_manifest_fails_verify(tmp_path, monkeypatch):
    store = ArtifactStore(tmp_path / "store")
    key, fields = _fields("evaluate", {})
    view, _ = store.compute("evaluate", key, _build("x"), fields)
    m = json.loads((view.path / "manifest.json").read_text())
    monkeypatch.setenv(signing.KEY_ENV, str(tmp_path / "someone-else.key"))
    assert any("no signing key" in p for p in _problems(store, "evaluate", key))  # verify never makes one up
    signing.signing_key()  # the other user's own key
    assert any("another key" in p for p in _problems(store, "evaluate", key))
    monkeypatch.undo()
    del m["signature"]
    (view.path / "manifest.json").write_text(json.dumps(m))
    assert any("not signed" in p for p in _problems(store, "evaluate", key))


def test_an_edit_upstream_breaks_the_digest_its_child_recorded(tmp_path):
    store = ArtifactStore(tmp_path)
    pkey, pfields = _fields("retrieve", {})
    parent, _ = store.compute("retrieve", pkey, _build("neighbours 1 2 3"), pfields)
    ckey, cfields = _fields("evaluate", {"retrieve": pkey})
    child, _ = store.compute("evaluate", ckey, _build("L2 3.25"), cfields)
    assert child.manifest["parent_files"] == {"retrieve": parent.manifest["files_digest"]}
    assert _problems(store, "evaluate", ckey) == []
    _forge(parent.path, "table.md", "neighbours 9 9 9", refresh_digest=True)
    problems = _problems(store, "evaluate", ckey)
    assert any("retrieve" in p and "not the ones this artifact was made from" in p for p in problems)


def test_reuse_refuses_a_manifest_that_names_a_parent_of_another_computation(tmp_path):
    store = ArtifactStore(tmp_path)
    k1, f1 = _fields("retrieve", {}, {"n": 1})
    k2, f2 = _fields("retrieve", {}, {"n": 2})
    store.compute("retrieve", k1, _build("one"), f1)
    store.compute("retrieve", k2, _build("two"), f2)
    ckey, cfields = _fields("evaluate", {"retrieve": k1})
    child, _ = store.compute("evaluate", ckey, _build("from one"), cfields)
    m = json.loads((child.path / "manifest.json").read_text())
    m["parents"] = {"retrieve": k2}  # the false tree: the manifest now claims it was made from k2
    (child.path / "manifest.json").write_text(json.dumps(m))

    assert any("not the hash" in p for p in _problems(store, "evaluate", ckey))
    assert "EDITED" in lineage_tree(store, "evaluate", ckey, statuses={})
    _, status = store.compute("evaluate", ckey, _build("from one"), cfields)
    assert status == "repaired"  # never reused silently
    assert store.read_manifest("evaluate", ckey)["parents"] == {"retrieve": k1}


def test_the_run_record_keeps_each_stage_files_digest(tmp_path):
    store = ArtifactStore(tmp_path)
    key, fields = _fields("evaluate", {})
    view, status = store.compute("evaluate", key, _build("x"), fields)
    record = RunRecord(store=store, run_id="r1")
    record.add("evaluate", key, status, 0.1)
    saved = json.loads(record.path.read_text())
    assert saved["stages"][0]["files_digest"] == view.manifest["files_digest"]


def test_a_signing_key_is_created_once_with_owner_only_access(tmp_path, monkeypatch):
    path = tmp_path / "cfg" / "signing.key"
    monkeypatch.setenv(signing.KEY_ENV, str(path))
    first = signing.signing_key()
    assert first is not None and len(first) == signing.KEY_BYTES
    assert signing.signing_key() == first
    assert path.stat().st_mode & 0o077 == 0


def test_a_symlinked_key_is_not_read(tmp_path, monkeypatch):
    real = tmp_path / "real.key"
    real.write_bytes(b"k" * signing.KEY_BYTES)
    link = tmp_path / "link.key"
    link.symlink_to(real)
    monkeypatch.setenv(signing.KEY_ENV, str(link))
    assert signing.signing_key(create=False) is None
    with pytest.raises(OSError):
        signing._read_key(link)

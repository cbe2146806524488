import json
import multiprocessing as mp
import os
import time
from pathlib import Path

import pytest

from kept_lib.engine.artifact_keys import artifact_key
from kept_lib.engine.store import ArtifactStore, StoreError


def _build_ok(out: Path, ckpt: Path) -> dict:
    (out / "data.txt").write_text("hello")
    (out / "sub").mkdir()
    (out / "sub" / "x.bin").write_bytes(b"\x00" * 100)
    return {"rows": 2}


FIELDS = {"parents": {}, "config": {"a": 1}, "code_version": "abc", "code_modules": [], "entry": "m:f"}


def test_compute_then_reuse(tmp_path):
    store = ArtifactStore(tmp_path)
    view, status = store.compute("s", "k1", _build_ok, FIELDS)
    assert status == "computed"
    m = view.manifest
    assert m["stage"] == "s" and m["key"] == "k1" and m["summary"] == {"rows": 2}
    assert m["files"]["data.txt"]["size"] == 5 and m["files"]["sub/x.bin"]["size"] == 100
    assert len(m["files"]["data.txt"]["sha256"]) == 64
    assert {"created", "seconds", "config", "code_version", "parents", "environment"} <= set(m)
    view2, status2 = store.compute("s", "k1", lambda o, c: pytest.fail("must not rebuild"), FIELDS)
    assert status2 == "reused" and view2.path == view.path
    assert not list((tmp_path / "s" / ".tmp").iterdir())


def test_exception_mid_write_leaves_nothing(tmp_path):
    store = ArtifactStore(tmp_path)

    def boom(out, ckpt):
        (out / "half.bin").write_bytes(b"x" * 10)
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        store.compute("s", "k", boom, FIELDS)
    assert not (tmp_path / "s" / "k").exists()
    assert store.get("s", "k") is None
    assert not list((tmp_path / "s" / ".tmp").iterdir())
    _, status = store.compute("s", "k", _build_ok, FIELDS)
    assert status == "computed"


@pytest.mark.parametrize("damage", ["delete_file", "truncate_file", "delete_manifest", "bad_manifest"])
def test_damaged_artifact_is_recomputed(tmp_path, damage, caplog):
    store = ArtifactStore(tmp_path)
    view, _ = store.compute("s", "k", _build_ok, FIELDS)
    if damage == "delete_file":
        (view.path / "data.txt").unlink()
    elif damage == "truncate_file":
        (view.path / "sub" / "x.bin").write_bytes(b"\x00")
    elif damage == "delete_manifest":
        (view.path / "manifest.json").unlink()
    else:
        (view.path / "manifest.json").write_text("{not json")
    assert store.check("s", "k") is not None
    with caplog.at_level("WARNING"):
        _, status = store.compute("s", "k", _build_ok, FIELDS)
    assert status == "repaired"
    assert "damaged" in caplog.text
    assert store.check("s", "k") is None
    assert list((tmp_path / "s" / ".damaged").iterdir())  # the damaged copy is kept aside, not deleted


def test_check_detects_changed_bytes(tmp_path):
    store = ArtifactStore(tmp_path)
    view, _ = store.compute("s", "k", _build_ok, FIELDS)
    (view.path / "data.txt").write_text("HELLO")  # same size, different content: sizes alone are not trusted
    assert "sha256" in store.check("s", "k").reason
    assert "sha256" in store.check("s", "k", deep=True).reason


def test_manifest_paths_cannot_leave_the_artifact(tmp_path):
    store = ArtifactStore(tmp_path)
    view, _ = store.compute("s", "k", _build_ok, FIELDS)
    secret = tmp_path / "secret.txt"
    secret.write_text("top secret")
    m = json.loads((view.path / "manifest.json").read_text())
    m["files"]["../../secret.txt"] = {"size": secret.stat().st_size, "sha256": "0" * 64}
    (view.path / "manifest.json").write_text(json.dumps(m))
    damage = store.check("s", "k")
    assert damage is not None and "outside" in damage.reason
    with pytest.raises(StoreError):
        store.path_for("..", "k")
    with pytest.raises(Exception, match="outside"):
        view.file("../../secret.txt")


def test_forced_rebuild_replaces_atomically(tmp_path):
    store = ArtifactStore(tmp_path)
    store.compute("s", "k", _build_ok, FIELDS)
    view, status = store.compute("s", "k", lambda o, c: ((o / "data.txt").write_text("v2"), {"v": 2})[1], FIELDS, force=True)
    assert status == "forced" and (view.path / "data.txt").read_text() == "v2"
    assert not (view.path / "sub").exists()


def _concurrent_worker(root: str, counter: str, barrier) -> str:
    store = ArtifactStore(root)

    def slow_build(out, ckpt):
        with open(counter, "a") as f:
            f.write("built\n")
        time.sleep(0.5)
        return _build_ok(out, ckpt)

    barrier.wait()
    _, status = store.compute("s", "same", slow_build, FIELDS)
    return status


@pytest.mark.slow
def test_two_processes_same_key_one_intact_artifact(tmp_path):
    ctx = mp.get_context("spawn")
    barrier = ctx.Manager().Barrier(2)
    counter = tmp_path / "builds.txt"
    with ctx.Pool(2) as pool:
        statuses = pool.starmap(_concurrent_worker, [(str(tmp_path / "store"), str(counter), barrier)] * 2)
    assert sorted(statuses) == ["computed", "reused"]
    assert counter.read_text().count("built") == 1
    store = ArtifactStore(tmp_path / "store")
    assert store.check("s", "same", deep=True) is None
    assert [p.name for p in (tmp_path / "store" / "s").iterdir() if not p.name.startswith(".")] == ["same"]


def test_key_depends_on_every_input():
    base = artifact_key("s", "v1", {"a": 1}, {"p": "k"})
    assert base == artifact_key("s", "v1", {"a": 1}, {"p": "k"})
    assert len({base, artifact_key("t", "v1", {"a": 1}, {"p": "k"}), artifact_key("s", "v2", {"a": 1}, {"p": "k"}),
                artifact_key("s", "v1", {"a": 2}, {"p": "k"}), artifact_key("s", "v1", {"a": 1}, {"p": "k2"})}) == 5


def test_resolve_by_prefix(tmp_path):
    store = ArtifactStore(tmp_path)
    store.compute("s", "abcdef", _build_ok, FIELDS)
    store.compute("t", "abcxyz", _build_ok, FIELDS)
    assert store.resolve("s/abc").key == "abcdef"
    assert store.resolve("abcd").stage == "s"
    with pytest.raises(StoreError, match="ambiguous"):
        store.resolve("abc")
    with pytest.raises(StoreError, match="no artifact"):
        store.resolve("zzz")


@pytest.mark.parametrize(("err", "words"), [(28, "is full"), (30, "not writable"), (13, "not writable")])
def test_full_or_read_only_store_gives_a_clear_error_and_keeps_existing_artifacts(tmp_path, monkeypatch, err, words):
    import errno as errno_mod
    import os as os_mod

    store = ArtifactStore(tmp_path)
    kept_view, _ = store.compute("s", "kept", _build_ok, FIELDS)

    def build_fails(out, ckpt):
        raise OSError(err, os_mod.strerror(err), str(out / "big.bin"))

    with pytest.raises(StoreError, match=words) as info:
        store.compute("s", "new", build_fails, FIELDS)
    assert str(tmp_path) in str(info.value)
    assert store.check("s", "kept", deep=True) is None  # nothing already computed is lost
    assert store.get("s", "new") is None and not list((tmp_path / "s" / ".tmp").iterdir())

    real_mkdir = Path.mkdir

    def read_only_mkdir(self, *a, **k):
        if ".tmp" in self.parts or ".locks" in self.parts:
            raise OSError(errno_mod.EROFS, "Read-only file system", str(self))
        return real_mkdir(self, *a, **k)

    monkeypatch.setattr(Path, "mkdir", read_only_mkdir)
    with pytest.raises(StoreError, match="not writable"):
        store.compute("t", "x", _build_ok, FIELDS)
    assert store.get("s", "kept") is not None  # reading still works on a read-only store


def test_read_only_store_still_serves_hits(tmp_path, monkeypatch):
    import errno as errno_mod

    store = ArtifactStore(tmp_path)
    store.compute("s", "k", _build_ok, FIELDS)

    def no_writes(*a, **k):
        raise OSError(errno_mod.EROFS, "Read-only file system")

    real_open = os.open

    def read_only_open(path, flags, *a, **k):  # a read-only filesystem: reading works, opening to write does not
        if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
            no_writes()
        return real_open(path, flags, *a, **k)

    monkeypatch.setattr("os.open", read_only_open)
    monkeypatch.setattr(Path, "mkdir", no_writes)
    view, status = store.compute("s", "k", lambda o, c: pytest.fail("must not rebuild"), FIELDS)
    assert status == "reused"

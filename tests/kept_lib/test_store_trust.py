"""Nothing in a store can lie (issue 20): damaged, foreign or edited manifests and changed bytes are caught by
reuse, by the consuming stage and by ``verify``; a wait on another process's lock is announced and
interruptible; a read-only store still serves a fully cached run's record keeping."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from kept_lib.engine import hashcache
from kept_lib.engine.lineage import RunRecord
from kept_lib.engine.dag import plan, run_planned_stage
from kept_lib.engine.stage_api import StageInputError
from kept_lib.engine.artifact_keys import artifact_key
from kept_lib.engine.store import ArtifactStore

REPO = Path(__file__).parents[2]


@pytest.fixture(autouse=True)
def private_hash_cache(tmp_path, monkeypatch):
    monkeypatch.setenv(hashcache.CACHE_ENV, str(tmp_path / "hash-cache.sqlite"))


def _art(store: ArtifactStore, stage: str, parents: dict[str, str], text: str = "hello") -> str:
    """An artifact whose key is the hash of what its manifest records (as the pipeline makes them)."""
    config = {"text": text}
    key = artifact_key(stage, "c0de", config, parents)
    fields = {"parents": parents, "config": config, "code_version": "c0de", "code_modules": [], "entry": "m:f"}

    def build(out: Path, ckpt: Path) -> dict:
        (out / "data.txt").write_text(text)
        return {}

    store.compute(stage, key, build, fields)
    return key


def _flip_bytes(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[0] ^= 0xFF
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))


# ------------------------------------------------------------------ point 3: content, not sizes


def test_same_size_change_is_damage_and_reuse_repairs_it(tmp_path):
    store = ArtifactStore(tmp_path)
    key = _art(store, "s", {})
    _flip_bytes(tmp_path / "s" / key / "data.txt")
    damage = store.check("s", key)
    assert damage is not None and "sha256" in damage.reason
    _, status = store.compute("s", key, lambda out, ckpt: ((out / "data.txt").write_text("hello"), {})[1],
                              {"parents": {}, "config": {"text": "hello"}, "code_version": "c0de"})
    assert status == "repaired"
    assert (tmp_path / "s" / key / "data.txt").read_text() == "hello"
    assert list((tmp_path / "s" / ".damaged").iterdir())  # the changed copy is kept aside


def test_verified_hashes_are_cached_by_stat_stamp(tmp_path, monkeypatch):
    store = ArtifactStore(tmp_path)
    key = _art(store, "s", {})
    hashed = []
    real = hashcache.sha256_file
    monkeypatch.setattr(hashcache, "sha256_file", lambda p: (hashed.append(Path(p).name), real(p))[1])
    # the commit hashed the file right after writing it: that hash may be "racy" (not trusted) for one more check
    assert store.check("s", key) is None
    time.sleep(2 * hashcache.RACY_NS / 1e9)
    assert store.check("s", key) is None
    n = len(hashed)
    assert n <= 2
    for _ in range(3):
        assert store.check("s", key) is None
    assert len(hashed) == n  # verified long after its last change: a check is a stat
    path = tmp_path / "s" / key / "data.txt"
    st = path.stat()
    _flip_bytes(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))  # even with the old mtime: the ctime moved
    assert store.check("s", key) is not None and len(hashed) == n + 1
    assert store.check("s", key, deep=True) is not None and len(hashed) == n + 2  # deep never trusts the cache


def test_an_unchanged_verified_folder_costs_one_lookup_not_one_per_file(tmp_path, monkeypatch):
    """A 10k-file dataset artifact is checked by every stage that reads it: once verified, a check stats its
    files and looks the folder's signature up once; any change of a file or of the manifest misses it."""
    store = ArtifactStore(tmp_path)

    def build(out: Path, ckpt: Path) -> dict:
        for i in range(50):
            (out / "frames").mkdir(exist_ok=True)
            (out / "frames" / f"{i}.txt").write_text(str(i))
        return {}

    store.compute("s", "k", build, {"parents": {}})
    time.sleep(2 * hashcache.RACY_NS / 1e9)
    assert store.check("s", "k") is None  # verifies every file, then remembers the folder
    lookups = []
    real = hashcache.HashCache.sha256
    monkeypatch.setattr(hashcache.HashCache, "sha256", lambda self, p, trust_cache=True: (lookups.append(p), real(self, p, trust_cache))[1])
    for _ in range(3):
        assert store.check("s", "k") is None
    assert lookups == []
    path = tmp_path / "s" / "k" / "frames" / "7.txt"
    st = path.stat()
    path.write_text("8")  # same size, other content
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    damage = store.check("s", "k")
    assert damage is not None and "frames/7.txt" in damage.reason and lookups


def test_hashes_primed_at_commit_are_trusted_when_the_build_wrote_early(tmp_path, monkeypatch):
    store = ArtifactStore(tmp_path)

    def slow_build(out: Path, ckpt: Path) -> dict:
        (out / "data.txt").write_text("hello")
        time.sleep(2 * hashcache.RACY_NS / 1e9)  # e.g. training after writing a file
        return {}

    store.compute("s", "k", slow_build, {"parents": {}})
    hashed = []
    monkeypatch.setattr(hashcache, "sha256_file", lambda p: hashed.append(p) or "0")
    assert store.check("s", "k") is None and hashed == []


def test_a_stage_never_consumes_a_changed_parent(tmp_path):
    from toy_kept.graph import TOY

    store = ArtifactStore(tmp_path)
    cfg = TOY.load_config([], ["source.delay_s=0", "double.delay_s=0", "total.delay_s=0"])
    the_plan = plan(TOY.graph, cfg)
    source, double = the_plan.get("source"), the_plan.get("double")
    run_planned_stage(store, source, cfg, show_progress=False)
    run_planned_stage(store, double, cfg, show_progress=False)
    values = tmp_path / "source" / source.key / "values.json"
    values.write_text(values.read_text().replace("1", "7"))  # same size, other numbers
    with pytest.raises(StageInputError, match="source"):
        run_planned_stage(store, double, cfg, force=True, show_progress=False)
    assert json.loads((tmp_path / "double" / double.key / "values.json").read_text()) == [0, 2, 4, 6, 8]
    # the next run repairs the parent as it repairs a missing file, then the forced stage reads good values
    assert run_planned_stage(store, source, cfg, show_progress=False)[1] == "computed"  # moved aside when refused
    assert run_planned_stage(store, double, cfg, force=True, show_progress=False)[1] == "forced"
    assert json.loads((tmp_path / "double" / double.key / "values.json").read_text()) == [0, 2, 4, 6, 8]


# ------------------------------------------------------------------ point 5: a manifest that is not an object


@pytest.mark.parametrize("text", ["[1, 2]", '"manifest"', "42", "null", "{trunc"])
def test_manifest_that_is_not_an_object_is_damage_and_repaired(tmp_path, text):
    store = ArtifactStore(tmp_path)
    key = _art(store, "s", {})
    (tmp_path / "s" / key / "manifest.json").write_text(text)
    assert store.read_manifest("s", key) is None
    assert store.check("s", key) is not None
    assert list(store.iter_manifests()) == []
    _, status = store.compute("s", key, lambda out, ckpt: ((out / "data.txt").write_text("hello"), {})[1],
                              {"parents": {}, "config": {"text": "hello"}, "code_version": "c0de"})
    assert status == "repaired" and store.check("s", key) is None


# ------------------------------------------------------------------ point 2: verify walks the folders


def _verify(store: ArtifactStore) -> dict[str, list[str]]:
    return {f"{folder.parent.name}/{folder.name}": problems for folder, problems in store.verify()}


def test_verify_reports_every_damaged_folder_with_its_path(tmp_path):
    store = ArtifactStore(tmp_path)
    a = _art(store, "a", {})
    b = _art(store, "b", {"a": a})
    names = {}
    for case in ["truncated", "json_list", "no_stage", "copied", "parents", "key_field", "swapped_parent", "bytes"]:
        names[case] = _art(store, "c", {"a": a, "b": b}, text=case)
    ok = _art(store, "c", {"a": a, "b": b}, text="ok")

    def manifest(key: str) -> Path:
        return tmp_path / "c" / key / "manifest.json"

    def edit(folder_key: str, **changes) -> None:
        m = json.loads(manifest(folder_key).read_text())
        m.update(changes)
        manifest(folder_key).write_text(json.dumps(m))

    manifest(names["truncated"]).write_text(manifest(names["truncated"]).read_text()[:40])
    manifest(names["json_list"]).write_text("[]")
    m = json.loads(manifest(names["no_stage"]).read_text())
    del m["stage"]
    manifest(names["no_stage"]).write_text(json.dumps(m))
    manifest(names["copied"]).write_text(manifest(ok).read_text())
    edit(names["parents"], parents={"a": a, "b": "f" * 32})
    edit(names["key_field"], key="0" * 32)
    edit(names["swapped_parent"], parents={"a": a, "b": a})  # exists, but is not what the key was made of
    _flip_bytes(tmp_path / "c" / names["bytes"] / "data.txt")

    report = _verify(store)
    assert report[f"a/{a}"] == [] and report[f"b/{b}"] == [] and report[f"c/{ok}"] == []
    assert len(report) == 3 + len(names)  # every folder once: the copied manifest does not hide its folder
    for case, key in names.items():
        assert report[f"c/{key}"], case
    assert any("not in the store" in p for p in report[f"c/{names['parents']}"])
    assert any("edited" in p for p in report[f"c/{names['swapped_parent']}"])
    assert any("sha256" in p for p in report[f"c/{names['bytes']}"])
    assert any(f"names 'c'/'{ok}'" in p for p in report[f"c/{names['copied']}"])


# ------------------------------------------------------------------ point 4: read-only store, run record


def test_run_record_on_a_read_only_store_warns_once_and_does_not_fail(tmp_path, monkeypatch, caplog):
    import errno

    import kept_lib.engine.lineage as lineage

    store = ArtifactStore(tmp_path)

    def read_only(*a, **k):
        raise OSError(errno.EROFS, "Read-only file system", str(tmp_path / "_runs"))

    monkeypatch.setattr(lineage, "write_json_atomic", read_only)
    record = RunRecord(store=store)
    with caplog.at_level("WARNING"):
        record.save()
        record.add("s", "k", "reused", 0.1)
        record.finish()
    warnings = [r for r in caplog.records if "run record" in r.getMessage()]
    assert len(warnings) == 1 and "not writable" in warnings[0].getMessage()


# ------------------------------------------------------------------ point 6: waiting for another process's lock

_HOLDER = """
import sys, time
from pathlib import Path
from kept_lib.engine.key_locks import key_lock
with key_lock(Path(sys.argv[1]).resolve(), "s", "k" * 32):  # as ArtifactStore(sys.argv[1]).compute takes it
    print("holding", flush=True)
    time.sleep(120)
"""

# A waiter like a Prefect task: the compute runs in a worker thread while the main thread waits on it.
_WAITER = """
import logging, sys
from concurrent.futures import ThreadPoolExecutor
from kept_lib.engine.key_locks import interrupt_lock_waits_on_signals
from kept_lib.engine.store import ArtifactStore
logging.basicConfig(level=logging.INFO, format="%(message)s")
interrupt_lock_waits_on_signals()  # as the kept CLI does
store = ArtifactStore(sys.argv[1])
def build(out, ckpt):
    (out / "x").write_text("x")
    return {}
with ThreadPoolExecutor(1) as pool:
    print(pool.submit(store.compute, "s", "k" * 32, build, {"parents": {}}).result()[1], flush=True)
"""


# Like a Prefect flow run: its own SIGTERM handler raises in the main thread, whose crash handling then waits
# for the task thread (which is waiting for the lock) before anything else runs.
_WAITER_UNDER_FOREIGN_HANDLER = """
import logging, signal, sys
from concurrent.futures import ThreadPoolExecutor
from kept_lib.engine.key_locks import interrupt_lock_waits_on_signals
from kept_lib.engine.store import ArtifactStore
logging.basicConfig(level=logging.INFO, format="%(message)s")
interrupt_lock_waits_on_signals()
class Terminated(Exception):
    pass
def raise_terminated(*a):
    raise Terminated()
signal.signal(signal.SIGTERM, raise_terminated)
store = ArtifactStore(sys.argv[1])
pool = ThreadPoolExecutor(1)
future = pool.submit(store.compute, "s", "k" * 32, lambda out, ckpt: {}, {"parents": {}})
try:
    future.result()
except Terminated:
    pool.shutdown(wait=True)  # returns only once the lock wait has ended
    print("task ended:", type(future.exception()).__name__, flush=True)
    sys.exit(143)
"""


def _start(code: str, root: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), str(root)], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


@pytest.mark.parametrize("sig, waiter_code", [(signal.SIGINT, _WAITER), (signal.SIGTERM, _WAITER),
                                              (signal.SIGTERM, _WAITER_UNDER_FOREIGN_HANDLER)])
def test_lock_wait_is_announced_once_and_a_signal_ends_it(tmp_path, sig, waiter_code):
    holder = _start(_HOLDER, tmp_path)
    try:
        assert holder.stdout.readline().strip() == "holding"
        waiter = _start(waiter_code, tmp_path)
        deadline = time.monotonic() + 30
        lines = []
        while time.monotonic() < deadline and not any("waiting for" in ln for ln in lines):
            lines.append(waiter.stderr.readline())
        assert any(f"waiting for s/{'k' * 12}, held by pid {holder.pid}" in ln and " since 20" in ln for ln in lines), lines
        time.sleep(1)  # a few polls: still one line
        started = time.monotonic()
        waiter.send_signal(sig)
        out, err = waiter.communicate(timeout=15)
        assert time.monotonic() - started < 10
        assert waiter.returncode != 0
        if waiter_code is _WAITER_UNDER_FOREIGN_HANDLER:
            assert "task ended: LockWaitInterrupted" in out
        assert ("".join(lines) + err).count("waiting for") == 1
    finally:
        holder.kill()
        holder.wait()
    # the holder was killed mid-hold: its lock is free again and the key computes
    done = _start(_WAITER, tmp_path)
    out, err = done.communicate(timeout=60)
    assert out.strip() == "computed", err

"""A disk that fills up during a stage ends in the store's one-line "full" error (issue 36, point 5).

Libraries that do their own I/O do not raise OSError(ENOSPC): tokenizers raises a plain
``Exception("No space left on device (os error 28)")`` and torch.save a ``RuntimeError`` about stream
positions; the store recognises them by their message or by the free space left on its disk.
"""

from __future__ import annotations

import errno
import shutil
import subprocess
import sys
import textwrap
from collections import namedtuple
from pathlib import Path

import pytest

from kept_lib.engine.stage_api import StageInputError
from kept_lib.engine.store import ArtifactStore, StoreError

FIELDS = {"parents": {}, "config": {}, "code_version": "v"}
Usage = namedtuple("Usage", "total used free")


def _raising(exc: BaseException):
    def build(out: Path, ckpt: Path):
        (out / "part.bin").write_bytes(b"x" * 10)
        raise exc
    return build


@pytest.mark.parametrize("exc", [
    Exception("No space left on device (os error 28)"),  # tokenizers' Tokenizer.save
    Exception("Error while serializing: IoError(Os { code: 28, kind: StorageFull, message: \"No space left\" })"),
    OSError(errno.ENOSPC, "No space left on device"),
    RuntimeError("saving failed"),  # wrapping an ENOSPC OSError (set as its cause below)
])
def test_a_full_disk_in_any_library_wording_is_the_stores_full_error(tmp_path, exc):
    if isinstance(exc, RuntimeError):
        exc.__cause__ = OSError(errno.ENOSPC, "No space left on device")
    store = ArtifactStore(tmp_path / "store")
    with pytest.raises(StoreError, match=r"the artifact store .* is full .*free space or set KEPT_ARTIFACTS") as e:
        store.compute("s", "k", _raising(exc), FIELDS)
    assert "\n" not in str(e.value)
    assert store.get("s", "k") is None and not list((tmp_path / "store" / "s" / ".tmp").iterdir())


def test_an_unworded_failure_is_full_only_when_the_disk_is_nearly_full(tmp_path, monkeypatch):
    store = ArtifactStore(tmp_path / "store")
    torch_words = RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 576 vs 534")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage(10**9, 10**9, 10**9))  # plenty free: a real bug
    with pytest.raises(RuntimeError, match="unexpected pos"):
        store.compute("s", "k", _raising(torch_words), FIELDS)
    def fill_then_fail(out, ckpt):  # the disk fills during the build
        monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage(10**9, 10**9, 4096))
        raise torch_words

    with pytest.raises(StoreError, match=r"is full \(0.0 MiB free; a stage failed with RuntimeError: \[enforce"):
        store.compute("s", "k", fill_then_fail, FIELDS)
    def fill_then_refuse(out, ckpt):
        monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage(10**9, 10**9, 4096))
        raise StageInputError("bad clip")

    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage(10**9, 10**9, 10**9))
    with pytest.raises(StageInputError, match="bad clip"):  # the user's data problem is never masked
        store.compute("s", "k", fill_then_refuse, FIELDS)


def _tmpfs_available() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"], capture_output=True)
    return probe.returncode == 0


@pytest.mark.slow
def test_a_really_full_disk_under_tokenizers_and_torch_is_one_store_error(tmp_path):
    """A store on a 512 kB tmpfs (a private mount namespace) filled by the libraries the stages save with."""
    if not _tmpfs_available():
        pytest.skip("needs unshare -m and mount (root in a mount namespace) for a small tmpfs")
    mnt = tmp_path / "small"
    mnt.mkdir()
    script = textwrap.dedent(f"""
        import sys
        import torch
        from tokenizers import Tokenizer, models
        from kept_lib.engine import store_errors
        from kept_lib.engine.store import ArtifactStore, StoreError

        store_errors.FULL_DISK_FREE_BYTES = 64 * 1024  # the margin, scaled to a 512 kB disk

        def tokenizer(out, ckpt):
            Tokenizer(models.WordLevel({{f"t{{i}}": i for i in range(60000)}}, unk_token="t0")).save(str(out / "t.json"))

        def weights(out, ckpt):
            torch.save(torch.zeros(200000), out / "w.pt")

        store = ArtifactStore({str(mnt)!r} + "/store")
        for name, build in (("tokenizer", tokenizer), ("weights", weights)):
            try:
                store.compute(name, "k", build, {{"parents": {{}}, "config": {{}}, "code_version": "v"}})
                print(name, "fit")
            except StoreError as e:
                print(name, "StoreError", e)
    """)
    proc = subprocess.run(["unshare", "-m", "sh", "-c", f'mount -t tmpfs -o size=512k tmpfs "{mnt}" && exec "$@"',
                           "sh", sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                          cwd=Path(__file__).parents[2])
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 2 and all(" StoreError the artifact store " in ln and " is full " in ln for ln in lines), \
        proc.stdout


def test_a_build_on_a_nearly_full_disk_stops_before_any_work(tmp_path, monkeypatch):
    store = ArtifactStore(tmp_path / "store")
    ran = []
    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage(10**9, 10**9, 10 * 2**20))  # 10 MiB free
    with pytest.raises(StoreError, match=r"is full: 10.0 MiB free, stage 's' needs 0 MiB \+ 64 MiB to spare"):
        store.compute("s", "k", lambda out, ckpt: ran.append(1) or {}, FIELDS)
    assert not ran


def test_require_free_space_counts_what_the_stage_will_write(tmp_path, monkeypatch):
    from kept_lib.engine.store_errors import FULL_DISK_FREE_BYTES, require_free_space

    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage(10**12, 0, FULL_DISK_FREE_BYTES + 5 * 2**30))
    require_free_space(tmp_path, 5 * 2**30, "a 5 GiB model")  # fits exactly
    with pytest.raises(StoreError, match="a 5 GiB model needs 5,121 MiB"):
        require_free_space(tmp_path, 5 * 2**30 + 2**20, "a 5 GiB model")

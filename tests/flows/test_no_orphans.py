"""No process outlives a `kept run` killed with SIGKILL (issue 36, point 4): Prefect's temporary server and any
other child are ended by flows/reaper.py once the run is gone."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _inprocess import ASSETS, NO_DELAY, TOY, toy_store_blocked_on_double
from _smoke import REPO

from flows.reaper import _processes, descendants

pytestmark = [pytest.mark.slow, pytest.mark.prefect]


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def test_kill_9_leaves_no_process_of_the_run(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ASSETS))
    store = tmp_path / "store"
    held = toy_store_blocked_on_double(store)  # the run blocks on double with its Prefect server up

    # no PREFECT_API_URL: the run starts its own temporary server, the child a kill -9 used to orphan
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env.update({"PYTHONPATH": os.pathsep.join([str(ASSETS), str(REPO)]), "KEPT_ARTIFACTS": str(store),
                "PREFECT_HOME": str(tmp_path / "prefect-home")})
    proc = subprocess.Popen([sys.executable, "-m", "flows.cli", "run", "--pipeline", TOY, *NO_DELAY], env=env,
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    seen: dict[int, str] = {}
    deadline = time.monotonic() + 240
    try:
        while not any("flows.reaper" not in c for c in seen.values()) or not (store / "_runs" / "latest.json").is_file():
            assert proc.poll() is None, "kept run ended before it could be killed"
            assert time.monotonic() < deadline, f"no child of kept run appeared: {seen}"
            table = _processes()
            seen.update({pid: _cmdline(pid) for pid in descendants({proc.pid}, table)})
            time.sleep(0.2)
        time.sleep(1.0)  # the reaper's scan has seen them too
        seen.update({pid: _cmdline(pid) for pid in descendants({proc.pid}, _processes())})
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        left = set(seen)
        until = time.monotonic() + 20
        while left and time.monotonic() < until:
            table = _processes()
            left = {pid for pid in seen if pid in table}
            time.sleep(0.2)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(held)
        for pid in set(seen) & set(_processes()):
            os.kill(pid, signal.SIGKILL)  # never leave them to the next test
    assert not left, {pid: seen[pid] for pid in left}

"""A SIGTERM ends `kept run` promptly (issue 20, point 6): never a hang after Prefect's "Crash detected".

The run waits on a store lock that this test holds (another process computing the same key), the most
blocking place a stage can be. Before the fix the stage ran in a worker thread that no signal reaches:
the flow crashed, and Python's exit then waited on that thread forever (kill -9 needed). Now the stage
runs in the main thread, the SIGTERM interrupts the wait, and the process exits with 128 + 15.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from _inprocess import ASSETS, NO_DELAY, TOY, recorded_stages, toy_store_blocked_on_double
from _smoke import REPO, with_prefect_api

from flows.shutdown import EXIT_GRACE_S

pytestmark = [pytest.mark.slow, pytest.mark.prefect]


def test_sigterm_while_waiting_on_a_store_lock_exits_promptly(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ASSETS))
    store = tmp_path / "store"
    held = toy_store_blocked_on_double(store)  # "another process" is computing double

    env = with_prefect_api({**os.environ, "PYTHONPATH": os.pathsep.join([str(ASSETS), str(REPO)]),
                            "KEPT_ARTIFACTS": str(store), "PREFECT_HOME": str(tmp_path / "prefect-home")})
    proc = subprocess.Popen([sys.executable, "-m", "flows.cli", "run", "--pipeline", TOY, *NO_DELAY], env=env,
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    latest = store / "_runs" / "latest.json"
    deadline = time.monotonic() + 300
    try:
        while "source" not in recorded_stages(latest):  # source done: now waiting on double
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "kept run never reached the lock"
            time.sleep(0.1)
        time.sleep(1.0)
        assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        sent = time.monotonic()
        out, err = proc.communicate(timeout=EXIT_GRACE_S + 40)
        took = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(held)
    assert proc.returncode == 128 + signal.SIGTERM, err[-3000:]
    assert took < EXIT_GRACE_S + 10, took
    assert "kept: run interrupted by SIGTERM" in err
    record = json.loads(latest.read_text())
    assert record["status"] == "failed"
    assert [s["stage"] for s in record["stages"]] == ["source"]

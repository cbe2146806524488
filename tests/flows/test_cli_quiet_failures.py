"""A failed or interrupted `kept run` prints `kept`'s own lines only: no Prefect traceback or "Crash detected"
before the `kept:` line (issue 36, point 5). Prefect's API and `kept -v` keep those records."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time

import pytest
from _inprocess import ASSETS, NO_DELAY, TOY, recorded_stages
from _smoke import REPO, read_only_bind_mount_available, with_prefect_api

from flows.prefect_env import set_console_level


def _record(name: str, level: int, msg: str) -> logging.LogRecord:
    return logging.LogRecord(name, level, __file__, 1, msg, None, None)


def test_the_quiet_console_leaves_out_prefects_account_of_a_failed_run():
    console = logging.StreamHandler(sys.stderr)  # a console handler on the root logger, as `kept` sets up
    root = logging.getLogger()
    root.addHandler(console)
    records = {
        "crash": _record("prefect.task_runs", logging.ERROR, "Crash detected! Execution was aborted by a termination signal."),
        "failed": _record("prefect.flow_runs", logging.ERROR, "Finished in state Failed('Flow run encountered an exception')"),
        "engine": _record("prefect.engine", logging.ERROR, "Engine execution exited with unexpected exception"),
        "draining": _record("EventsWorker", logging.WARNING, "Still processing items: 4 items remaining..."),
        "run warning": _record("prefect.task_runs", logging.WARNING, "Task run is slow"),
        "kept's own": _record("kept.lineage", logging.WARNING, "the run record is not written"),
        "client error": _record("prefect.client", logging.ERROR, "API unreachable"),  # not a run's failure
    }
    try:
        set_console_level(verbose=False)
        shown = {name for name, r in records.items() if console.filter(r)}
        assert shown == {"run warning", "kept's own", "client error"}
        set_console_level(verbose=True)  # -v: everything again
        assert all(console.filter(r) for r in records.values())
    finally:
        root.removeHandler(console)


def _only_kept_lines(err: str) -> list[str]:
    """stderr's lines, checked to be `kept`'s own: `kept: ...`, a stage line, or kept's own warnings."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    foreign = [ln for ln in lines if not (ln.startswith(("kept: ", "  ", "WARNING kept.")))]
    assert not foreign and "Traceback" not in err and "Crash detected" not in err, err[-4000:]
    return lines


def _env(tmp_path, store) -> dict[str, str]:
    return with_prefect_api({**os.environ, "PYTHONPATH": os.pathsep.join([str(ASSETS), str(REPO)]),
                             "KEPT_ARTIFACTS": str(store), "PREFECT_HOME": str(tmp_path / "prefect-home")})


@pytest.mark.slow
@pytest.mark.prefect
def test_sigterm_during_a_stage_prints_no_crash_lines_before_the_kept_line(tmp_path):
    store = tmp_path / "store"
    slow_double = [o for o in NO_DELAY if not o.startswith("double.")] + ["double.delay_s=120"]
    proc = subprocess.Popen([sys.executable, "-m", "flows.cli", "run", "--pipeline", TOY, *slow_double],
                            env=_env(tmp_path, store), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    latest = store / "_runs" / "latest.json"
    deadline = time.monotonic() + 300
    try:
        while "source" not in recorded_stages(latest):  # source done: double is running
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "kept run never reached double"
            time.sleep(0.1)
        time.sleep(2.0)
        proc.send_signal(signal.SIGTERM)
        try:
            _out, err = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:  # say where it hung (the shutdown is bounded by EXIT_GRACE_S)
            proc.kill()
            out, err = proc.communicate()
            pytest.fail(f"kept run did not exit 120 s after SIGTERM; stderr:\n{err[-3000:]}\nstdout:\n{out[-2000:]}")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 128 + signal.SIGTERM, err[-3000:]
    lines = _only_kept_lines(err)
    assert lines[-1].startswith("kept: run interrupted by SIGTERM"), err


@pytest.mark.slow
@pytest.mark.prefect
def test_a_read_only_store_that_must_compute_prints_the_kept_line_and_no_traceback(tmp_path):
    if not read_only_bind_mount_available():
        pytest.skip("needs unshare -m and mount (root in a mount namespace) for a read-only bind mount")
    store = tmp_path / "store"
    env = _env(tmp_path, store)
    cmd = [sys.executable, "-m", "flows.cli", "run", "--pipeline", TOY, *NO_DELAY]
    first = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr[-3000:]
    mount = f'mount --bind "{store}" "{store}" && mount -o remount,bind,ro "{store}" && exec "$@"'
    proc = subprocess.run(["unshare", "-m", "sh", "-c", mount, "sh", *cmd, "source.n=2"], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr[-3000:]
    lines = _only_kept_lines(proc.stderr)
    assert lines[-1].startswith(f"kept: the artifact store {store} is not writable"), proc.stderr


def test_a_sigterm_wrapped_by_a_library_is_still_the_one_interrupted_line(tmp_path, monkeypatch, capfd):
    """A SIGTERM landing in ``import torch`` surfaced as torch's ``RuntimeError: Error calling __set_name__``
    (caused by Terminated): a traceback and exit 1 instead of the interrupted line and 143."""
    from _inprocess import isolate_env, kept_main

    from flows import cli, shutdown

    isolate_env(monkeypatch, tmp_path / "store", tmp_path / "prefect")
    monkeypatch.setattr(shutdown, "received_signals", [])

    class RaisesInSetName:
        def __set_name__(self, owner, name):
            shutdown.raise_terminated(signal.SIGTERM, None)

    def importing_torch(args):
        type("OpOverload", (), {"_namespace": RaisesInSetName()})  # what torch/_ops.py's class creation does

    monkeypatch.setitem(cli.COMMANDS, "plan", importing_torch)
    rc, out, err = kept_main(capfd, "plan")
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 128 + signal.SIGTERM and len(lines) == 1, err
    assert lines[0].startswith("kept: plan interrupted by SIGTERM") and "Traceback" not in err
    monkeypatch.setattr(shutdown, "received_signals", [])  # no signal: a RuntimeError is a bug, raised as such
    monkeypatch.setitem(cli.COMMANDS, "plan", lambda args: (_ for _ in ()).throw(RuntimeError("a bug")))
    with pytest.raises(RuntimeError, match="a bug"):
        kept_main(capfd, "plan")

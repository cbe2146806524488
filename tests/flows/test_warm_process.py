"""The warm process beside `kept server` (flows/warm_process.py; issue 37, point 3): runs that do not import
Prefect again behave as runs in their own process do: the same output and exit status, the code on disk,
signals, and no command left behind by a caller that dies."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _inprocess import ASSETS, NO_DELAY, TOY
from _smoke import REPO, free_port

from flows.warm_client import LOG_NAME, TERM_GRACE_S

pytestmark = [pytest.mark.slow, pytest.mark.prefect]


class Warm:
    """A `kept server` with its own home, the toy pipeline copied where a test may edit it, and a store."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.home = root / "server-home"
        shutil.copytree(ASSETS / "toy_kept", root / "pkgs" / "toy_kept")
        self.env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "KEPT_IN_WARM_PROCESS")}
        self.env.update({"KEPT_SERVER_HOME": str(self.home), "KEPT_ARTIFACTS": str(root / "store"),
                         "PREFECT_HOME": str(root / "prefect-home"),
                         "PYTHONPATH": os.pathsep.join([str(root / "pkgs"), str(REPO)])})

    def kept(self, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "flows.cli", *args], env=env or self.env, cwd=REPO,
                              capture_output=True, text=True, timeout=300)

    def log(self) -> list[str]:
        path = self.home / LOG_NAME
        return path.read_text().splitlines() if path.exists() else []

    def served(self) -> int:
        return sum(" running " in line for line in self.log())

    def warm_pid(self) -> int | None:
        for line in self.kept("server", "status").stdout.splitlines():
            if line.startswith("warm process: running (pid "):
                return int(line.split("pid ")[1].rstrip(")"))
        return None

    def wait_until_warm(self) -> int:
        deadline = time.monotonic() + 120
        while (pid := self.warm_pid()) is None or not any("serving on" in line for line in self.log()):
            assert time.monotonic() < deadline, self.log()
            time.sleep(0.5)
        return pid


@pytest.fixture(scope="module")
def warm(tmp_path_factory):
    w = Warm(tmp_path_factory.mktemp("warm"))
    started = w.kept("server", "start", "--port", str(free_port()))
    assert started.returncode == 0, started.stderr[-2000:]
    try:
        first = w.kept("run", "--pipeline", TOY, *NO_DELAY)  # through the server, in its own process: starts the warm one
        assert first.returncode == 0, first.stderr[-3000:]
        w.wait_until_warm()
        yield w
    finally:
        w.kept("server", "stop")


def _records(store: Path) -> dict:
    return json.loads((store / "_runs" / "latest.json").read_text())


def test_a_run_in_the_warm_process_prints_and_exits_as_its_own_process_would(warm):
    before = warm.served()
    forced = warm.kept("run", "--pipeline", TOY, *NO_DELAY, "--force", "double")
    assert forced.returncode == 0, forced.stderr[-3000:]
    assert warm.served() == before + 1  # the warm process ran it
    lines = forced.stderr.splitlines()
    assert lines[0] == "kept: 3 stages planned (source, double, total)"
    assert [ln.split()[2] for ln in lines[1:3]] == ["reused", "forced"]
    assert lines[4].startswith("run ") and "1 forced" in lines[4]
    assert forced.stdout.strip().startswith(str(warm.root / "store" / "total"))
    record = _records(warm.root / "store")
    assert record["status"] == "completed" and record["flow_run_id"]
    assert [s["status"] for s in record["stages"]][:2] == ["reused", "forced"]

    bad = warm.kept("run", "--pipeline", TOY, "double.factr=3")
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == [bad.stderr.strip().splitlines()[0]]
    assert bad.stderr.startswith("kept: ") and "did you mean 'double.factor'" in bad.stderr
    assert warm.served() == before + 2

    cold = warm.kept("run", "--pipeline", TOY, *NO_DELAY, "--force", "double",
                     env={**warm.env, "KEPT_IN_WARM_PROCESS": "1"})  # the same command in its own process
    assert cold.returncode == 0 and warm.served() == before + 2
    shape = lambda text: [" ".join(ln.split()[:3]) for ln in text.splitlines() if not ln.startswith("run ")]  # noqa: E731
    assert shape(cold.stderr) == shape(forced.stderr)
    assert cold.stdout == forced.stdout


def test_an_edited_stage_runs_as_edited_under_its_new_key(warm):
    store = warm.root / "store"
    first = warm.kept("run", "--pipeline", TOY, *NO_DELAY)
    assert first.returncode == 0, first.stderr[-3000:]
    key = {s["stage"]: s["key"] for s in _records(store)["stages"]}["double"]
    double = warm.root / "pkgs" / "toy_kept" / "double.py"
    text = double.read_text()
    double.write_text(text.replace("scale(values, ctx.config.factor)", "scale(values, ctx.config.factor + 1)"))
    try:
        before = warm.served()
        edited = warm.kept("run", "--pipeline", TOY, *NO_DELAY)
        assert edited.returncode == 0, edited.stderr[-3000:]
        assert warm.served() == before + 1
        stages = {s["stage"]: s for s in _records(store)["stages"]}
        assert stages["double"]["key"] != key and stages["double"]["status"] == "computed"
        source = json.loads((store / "source" / stages["source"]["key"] / "values.json").read_text())
        doubled = json.loads((store / "double" / stages["double"]["key"] / "values.json").read_text())
        factor = doubled[1] / source[1]
        assert doubled == [v * factor for v in source] and factor == int(factor)
        assert json.loads((store / "double" / key / "values.json").read_text()) == [v * (factor - 1) for v in source]
    finally:
        double.write_text(text)


def test_other_prefect_settings_run_in_their_own_process(warm):
    before = warm.served()
    other = warm.kept("run", "--pipeline", TOY, *NO_DELAY, env={**warm.env, "PREFECT_LOGGING_LEVEL": "DEBUG"})
    assert other.returncode == 0, other.stderr[-3000:]
    assert warm.served() == before
    assert "other settings: $PREFECT_LOGGING_LEVEL" in warm.log()[-1]


def test_a_signal_reaches_the_command_and_a_killed_caller_takes_its_command_along(warm):
    slow = ["source.delay_s=0", "double.delay_s=60", "total.delay_s=0", "--force", "double"]
    for how in ("sigterm", "kill"):
        before = warm.served()
        proc = subprocess.Popen([sys.executable, "-m", "flows.cli", "run", "--pipeline", TOY, *slow], env=warm.env,
                                cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 120
        while warm.served() == before:
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.2)
        child = int(warm.log()[-1].rsplit("pid ", 1)[1])
        time.sleep(3.0)  # inside double's delay
        if how == "sigterm":
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=60)
            assert proc.returncode == 128 + signal.SIGTERM, err[-3000:]
            assert "kept: run interrupted by SIGTERM" in err
        else:
            proc.kill()
            proc.wait()
        deadline = time.monotonic() + TERM_GRACE_S + 40
        while Path(f"/proc/{child}").exists():
            assert time.monotonic() < deadline, f"the warm process's child {child} outlived its caller ({how})"
            time.sleep(0.2)
        assert f"pid {child} exited" in "\n".join(warm.log())
    record = _records(warm.root / "store")
    assert record["status"] == "failed" and [s["stage"] for s in record["stages"]] == ["source"]


def test_server_stop_stops_the_warm_process(tmp_path):
    w = Warm(tmp_path)
    assert w.kept("server", "start", "--port", str(free_port())).returncode == 0
    try:
        assert w.kept("run", "--pipeline", TOY, *NO_DELAY).returncode == 0
        pid = w.wait_until_warm()
    finally:
        w.kept("server", "stop")
    deadline = time.monotonic() + 30
    while Path(f"/proc/{pid}").exists() and Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z":
        assert time.monotonic() < deadline, "the warm process outlived `kept server stop`"
        time.sleep(0.2)
    assert not (w.home / "kept-warm.sock").exists()

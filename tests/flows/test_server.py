"""`kept server start | stop | status` (issue 37, point 3): a persistent per-user Prefect server that runs use."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from _smoke import REPO, free_port

pytestmark = [pytest.mark.slow, pytest.mark.prefect]


def _kept(env, *args):
    return subprocess.run([sys.executable, "-m", "flows.cli", *args], env=env, cwd=REPO, capture_output=True,
                          text=True, timeout=300)


def _resolved_api_url(env) -> str:
    code = "import os; from flows.prefect_env import configure_prefect_env; configure_prefect_env(); " \
           "print(os.environ.get('PREFECT_API_URL', ''))"
    return subprocess.run([sys.executable, "-c", code], env=env, cwd=REPO, capture_output=True, text=True,
                          timeout=60).stdout.strip()


def test_a_started_server_is_used_by_runs_until_stopped(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env["KEPT_SERVER_HOME"] = str(tmp_path / "server-home")
    port = free_port()
    url = f"http://127.0.0.1:{port}/api"
    assert _resolved_api_url(env) == ""  # no server: the temporary one, as before
    try:
        started = _kept(env, "server", "start", "--port", str(port))
        assert started.returncode == 0, started.stderr[-2000:]
        assert f"kept server started: {url}" in started.stdout
        status = _kept(env, "server", "status")
        assert f"running, answering: {url}" in status.stdout
        assert _resolved_api_url(env) == url  # what `kept run` then talks to
        assert _resolved_api_url({**env, "PREFECT_API_URL": "http://127.0.0.1:1/api"}) == "http://127.0.0.1:1/api"
        again = _kept(env, "server", "start", "--port", str(port))
        assert "already running" in again.stdout
    finally:
        stopped = _kept(env, "server", "stop")
    assert "kept server stopped" in stopped.stdout
    assert "not running" in _kept(env, "server", "status").stdout
    assert _resolved_api_url(env) == ""
    assert not (tmp_path / "server-home" / "server.pid").exists()

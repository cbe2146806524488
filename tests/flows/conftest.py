"""Fixtures of the end-to-end smoke tests: one full smoke run per test session, copied per test.

``full_store`` runs every KEPT stage once on the smoke world (about a minute on 2 cores); tests that
change something work on ``store_copy``, so only what their change reaches recomputes.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
import warnings
from pathlib import Path

import pytest
from _smoke import SHARED_API_ENV, kept


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session", autouse=True)
def shared_prefect_server(tmp_path_factory):
    """One ``prefect server start`` on loopback for the session's ``kept`` processes (see
    ``_smoke.with_prefect_api``). If it does not come up, the processes start their own temporary servers."""
    home = tmp_path_factory.mktemp("prefect-server-home")
    port = _free_port()
    url = f"http://127.0.0.1:{port}/api"
    env = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "PREFECT_UI_ENABLED": "false"}
    env.pop("PREFECT_API_URL", None)
    prefect_cli = Path(sys.executable).with_name("prefect")
    cmd = [str(prefect_cli) if prefect_cli.exists() else "prefect", "server", "start", "--host", "127.0.0.1",
           "--port", str(port), "--no-services"]
    log = open(home / "server.log", "w")
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 120  # a fresh database migrates first (15-22 s here)
    ready = False
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2) as r:
                ready = r.status == 200
        except OSError:
            pass
        if ready:
            break
        time.sleep(0.5)
    if ready:
        os.environ[SHARED_API_ENV] = url
    else:
        warnings.warn(f"shared Prefect server did not start (see {home / 'server.log'}); kept processes run ephemeral")
    try:
        yield url if ready else None
    finally:
        os.environ.pop(SHARED_API_ENV, None)
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


@pytest.fixture(scope="session")
def prefect_home(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("prefect-home")


@pytest.fixture(scope="session")
def full_store(tmp_path_factory, prefect_home) -> Path:
    """A store holding one complete smoke run (its latest run record is that run, all stages computed)."""
    store = tmp_path_factory.mktemp("store")
    kept(store, prefect_home, "run", ephemeral=True)  # the user's default: a temporary server of its own
    return store


@pytest.fixture
def store_copy(full_store, tmp_path) -> Path:
    dst = tmp_path / "store"
    shutil.copytree(full_store, dst, ignore=shutil.ignore_patterns("_prefect"))  # Prefect cache records hold abs paths
    return dst

"""Prefect's temporary API server, started before Prefect is imported, so that its start-up overlaps ours.

Without a server of the user's (``PREFECT_API_URL``, a profile, ``prefect.toml``, `kept server start`) Prefect
starts a temporary server when the first flow runs: it imports its whole server package into the run's
process (~2.5 s on 2 cores) only to launch ``uvicorn`` in a subprocess, then waits for that subprocess
to import the same package and migrate the database (~4 s). For a one-stage recompute that is most of the
run. Here the same subprocess is launched by ``kept run`` itself, as soon as it knows there is something to
compute and before it imports Prefect: the server starts on one core while the run imports Prefect on the
other, the run's process never imports the server package, and Prefect talks to it as to any server
(``PREFECT_API_URL``).

The command line and environment are those of Prefect's own ``SubprocessASGIServer`` (Prefect 3.9:
``prefect.server.api.server``; ephemeral mode, no UI, port chosen the same way and retried when uvicorn
exits with 3 because another process took it); tests/flows/test_temporary_server.py checks them against
Prefect's so an upgrade that changes Prefect's launch fails there. The server is stopped at exit, after
Prefect's own exit handlers have flushed their logs and events to it (``atexit`` runs the handler
registered first last); `kept`'s reaper (flows/reaper.py) stops it if `kept` is killed.
"""

from __future__ import annotations

import atexit
import importlib.util
import os
import random
import socket
import subprocess
import sys
import time
from pathlib import Path

from flows.server import healthy

HOST = "127.0.0.1"
PORT_RANGE = range(8000, 9000)  # Prefect's SubprocessASGIServer._port_range
PORT_TAKEN_EXIT_CODE = 3  # uvicorn's exit status when it cannot bind
STOP_GRACE_S = 5.0
DEFAULT_START_TIMEOUT_S = 180.0  # flows.prefect_env sets PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS to this
#: What Prefect's launcher adds to the server's environment (SubprocessASGIServer._run_uvicorn_command).
SERVER_ENV = {"PREFECT_UI_ENABLED": "0", "PREFECT__SERVER_EPHEMERAL": "1", "PREFECT__SERVER_FINAL": "1"}


class ServerStartError(RuntimeError):
    """The temporary server exited or did not answer in time."""


def _port_is_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind((HOST, port))
        except OSError:
            return False
    return True


def _free_port() -> int:
    for _ in range(10):
        if _port_is_free(port := random.choice(PORT_RANGE)):
            return port
        time.sleep(random.uniform(0.1, 0.5))
    raise ServerStartError(f"no free port in {PORT_RANGE.start}-{PORT_RANGE.stop - 1} for a temporary Prefect server")


def server_command(port: int) -> list[str]:
    """The command that runs Prefect's API app under uvicorn on ``port`` (as SubprocessASGIServer does)."""
    spec = importlib.util.find_spec("prefect")
    if spec is None or not spec.submodule_search_locations:
        raise ServerStartError("prefect is not installed")
    app_dir = Path(next(iter(spec.submodule_search_locations))).parent
    return [sys.executable, "-m", "uvicorn", "--app-dir", str(app_dir), "--factory",
            "prefect.server.api.server:create_app", "--host", HOST, "--port", str(port), "--log-level", "error",
            "--lifespan", "on"]


class TemporaryPrefectServer:
    """One temporary Prefect API server, started at once and waited for later (``wait_until_up``)."""

    def __init__(self) -> None:
        self.port = _free_port()
        self.process: subprocess.Popen | None = self._launch()
        atexit.register(self.stop)

    @property
    def api_url(self) -> str:
        return f"http://{HOST}:{self.port}/api"

    def _launch(self) -> subprocess.Popen:
        env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}  # as in Prefect's: not its own client
        return subprocess.Popen(server_command(self.port), env={**env, **SERVER_ENV}, stdin=subprocess.DEVNULL)

    def wait_until_up(self, timeout_s: float | None = None) -> None:
        """Block until the server answers ``/health``; a port another process took meanwhile is replaced by
        another (Prefect does the same; ``PREFECT_API_URL`` is updated)."""
        if timeout_s is None:
            timeout_s = float(os.environ.get("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS") or DEFAULT_START_TIMEOUT_S)
        deadline = time.monotonic() + timeout_s
        while not healthy(self.api_url):
            assert self.process is not None, "wait_until_up after stop"
            code = self.process.poll()
            if code == PORT_TAKEN_EXIT_CODE:
                self.port = _free_port()
                self.process = self._launch()
                os.environ["PREFECT_API_URL"] = self.api_url
            elif code is not None:
                raise ServerStartError(f"the temporary Prefect server ({' '.join(server_command(self.port)[1:4])} ...) "
                                       f"exited with status {code} before it answered on {self.api_url}")
            if time.monotonic() > deadline:
                raise ServerStartError(f"the temporary Prefect server did not answer on {self.api_url} within "
                                       f"{timeout_s:.0f} s (PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS)")
            time.sleep(0.1)

    def stop(self) -> None:
        """Terminate the server (then kill it after ``STOP_GRACE_S``); idempotent."""
        process, self.process = self.process, None
        if process is None or process.poll() is not None:
            return
        process.terminate()
        try:
            process.wait(timeout=STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def start_unless_configured() -> TemporaryPrefectServer | None:
    """Start a temporary server and point ``PREFECT_API_URL`` at it, unless Prefect already has a server
    (``flows.prefect_api.configured_prefect_api``) or its temporary servers are switched off
    (``PREFECT_SERVER_EPHEMERAL_ENABLED=false``). Call before importing Prefect."""
    from flows.prefect_api import configured_prefect_api

    if configured_prefect_api() is not None:
        return None
    if os.environ.get("PREFECT_SERVER_EPHEMERAL_ENABLED", "true").strip().lower() in ("0", "false", "no", "off"):
        return None
    if "prefect.context" in sys.modules:  # Prefect already loaded its settings (an in-process caller): leave it be
        return None
    server = TemporaryPrefectServer()
    os.environ["PREFECT_API_URL"] = server.api_url
    return server

"""`kept server start | stop | status`: one persistent local Prefect server per user, which runs then use.

Without a server every `kept run` that has work to do starts Prefect's temporary server in its own process
(several seconds on 2 cores, more under load) and stops it at the end; for a one-stage recompute that
start-up dominates. `kept server start` starts Prefect's own background server (`prefect server start
--background`, which keeps its pid in ``$PREFECT_HOME/server.pid``) once, with a home of its own per user
(``$KEPT_SERVER_HOME``, default ``$XDG_STATE_HOME/kept/prefect-server``, i.e. ``~/.local/state/kept/...``):
never the repo's ``.prefect/``, which the test suite and the temporary servers use. While it runs, every
`kept` command that sets up Prefect (``configure_prefect_env``) points ``PREFECT_API_URL`` at it, unless the
user has set ``PREFECT_API_URL`` already; its UI shows every run. The first such run also starts the warm
process beside it (flows/warm_process.py), in which later runs start without importing Prefect again.
`kept server stop` stops both (`prefect server stop`); a server that died leaves nothing in force: runs go
back to temporary servers.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

SERVER_HOME_ENV = "KEPT_SERVER_HOME"
DEFAULT_PORT = 4242  # not Prefect's 4200, so a user's own `prefect server start` keeps its port
HOST = "127.0.0.1"
INFO_FILE = "kept-server.json"  # {"url": ..., "port": ...} beside Prefect's own server.pid
PID_FILE = "server.pid"  # prefect.cli._server_utils.SERVER_PID_FILE_NAME
START_TIMEOUT_S = 180.0  # a cold start migrates a fresh database: 15-22 s idle on 2 cores, far more under load


def server_home() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state"
    return Path(os.environ.get(SERVER_HOME_ENV) or Path(base) / "kept" / "prefect-server").expanduser()


def _server_env(home: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env.update({"PREFECT_HOME": str(home), "DO_NOT_TRACK": "1", "PREFECT_SERVER_ANALYTICS_ENABLED": "false"})
    return env


def server_pid(home: Path) -> int | None:
    """The background server's pid if that process is alive, else None."""
    try:
        pid = int((home / PID_FILE).read_text().strip())
        os.kill(pid, 0)
    except (OSError, ValueError):
        return None
    return pid


def _info(home: Path) -> dict | None:
    try:
        info = json.loads((home / INFO_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return info if isinstance(info, dict) and isinstance(info.get("url"), str) else None


def running_server_url() -> str | None:
    """The API URL of this user's `kept server` if it is running (its process alive), else None."""
    home = server_home()
    info = _info(home)
    return info["url"] if info and server_pid(home) is not None else None


def healthy(url: str, timeout: float = 2.0) -> bool:
    try:
        with urllib.request.urlopen(f"{url}/health", timeout=timeout) as response:  # noqa: S310 (loopback)
            return response.status == 200
    except (OSError, urllib.error.URLError, ValueError):
        return False


def start(port: int = DEFAULT_PORT) -> tuple[str, str]:
    """Start the server unless it runs; wait until it answers. Returns (url, "started" | "already running")."""
    home = server_home()
    if (url := running_server_url()) is not None:
        return url, "already running"
    home.mkdir(parents=True, exist_ok=True, mode=0o700)
    (home / PID_FILE).unlink(missing_ok=True)  # a stale pid file (the server died) would block Prefect's start
    url = f"http://{HOST}:{port}/api"
    done = subprocess.run([sys.executable, "-m", "prefect", "server", "start", "--background", "--host", HOST,
                           "--port", str(port)], env=_server_env(home), capture_output=True, text=True)
    if done.returncode != 0:
        last = (done.stderr.strip() or done.stdout.strip()).splitlines()[-1:] or ["(no output)"]
        raise RuntimeError(f"prefect server start failed: {last[0][:300]}")
    (home / INFO_FILE).write_text(json.dumps({"url": url, "port": port}), encoding="utf-8")
    deadline = time.monotonic() + START_TIMEOUT_S
    while not healthy(url):
        if server_pid(home) is None:
            raise RuntimeError(f"the Prefect server started in {home} exited before it answered on {url}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"the Prefect server in {home} did not answer on {url} within {START_TIMEOUT_S:.0f} s")
        time.sleep(0.5)
    return url, "started"


def stop() -> bool:
    """Stop the server (Prefect's `server stop`); False if none was running."""
    from flows.warm_client import stop_warm_process

    home = server_home()
    stop_warm_process(home)  # it takes no new command, and ends once the running ones have
    was_running = server_pid(home) is not None
    if was_running:
        subprocess.run([sys.executable, "-m", "prefect", "server", "stop"], env=_server_env(home),
                       capture_output=True, text=True)
    (home / INFO_FILE).unlink(missing_ok=True)
    return was_running


def status() -> dict:
    from flows.warm_client import warm_process_pid

    home = server_home()
    info, pid = _info(home), server_pid(home)
    url = info["url"] if info else None
    return {"home": str(home), "pid": pid, "url": url, "running": pid is not None and url is not None,
            "healthy": bool(pid and url and healthy(url)), "warm_pid": warm_process_pid(home)}

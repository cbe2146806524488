"""Helpers of the end-to-end tests on the smoke world (tests/assets/smoke.yaml): `kept` as a subprocess,
run records, store checks. The fixtures that use them are in tests/flows/conftest.py."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

from kept_lib.pipeline import KEPT


def free_port() -> int:
    """A local port nothing listens on now (bound, then closed)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def read_only_bind_mount_available() -> bool:
    """Whether this process may make a read-only bind mount in a private mount namespace (``unshare -m``): how
    the read-only-store tests make a store unwritable for root, whom permission bits do not stop."""
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-m", "sh", "-c", "mount --bind /tmp /tmp && mount -o remount,bind,ro /tmp"],
                           capture_output=True)
    return probe.returncode == 0


REPO = Path(__file__).parents[2]
SMOKE = REPO / "tests" / "assets" / "smoke.yaml"
# commands that plan with a config: the smoke one (show and lineage default to the artifact it plans)
CONFIGURED_COMMANDS = ("run", "plan", "show", "lineage", "results", "export-predictions", "score")
STAGES = KEPT.graph.names  # derived from the DAG (kept_lib/pipeline.py)


class SharedPrefectServer:
    """One Prefect API server for a test session's ``kept`` processes: Prefect's own ``SubprocessASGIServer``
    (what each process would otherwise start as its temporary server), on a home of its own, started on first
    use (so tests that start no ``kept`` process pay nothing) and stopped by the session fixture in
    conftest.py. If it does not come up, ``url()`` is None and the processes start their own servers."""

    def __init__(self) -> None:
        self.server = None
        self.home: Path | None = None
        self.tried = False

    def url(self) -> str | None:
        if not self.tried:
            self.tried = True
            self._start()
        return self.server.api_url if self.server is not None else None

    def _start(self) -> None:
        from prefect.server.api.server import SubprocessASGIServer
        from prefect.settings import PREFECT_HOME, temporary_settings

        self.home = Path(tempfile.mkdtemp(prefix="kept-test-prefect-server-"))
        # An explicit port: the class keeps one instance per port, and prefect_test_harness (in-process
        # tests) uses the port-less one, which must not be this server.
        server = SubprocessASGIServer(port=free_port())
        try:
            with temporary_settings({PREFECT_HOME: str(self.home)}):  # its database lives in that home
                server.start(timeout=120)  # a fresh database migrates first (15-22 s on 2 cores)
        except Exception as e:  # noqa: BLE001 - any failure: the processes run their own servers
            warnings.warn(f"shared Prefect server did not start ({e}); kept processes run ephemeral")
            server.stop()
            return
        self.server = server

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None
        if self.home is not None:
            shutil.rmtree(self.home, ignore_errors=True)
            self.home = None


SHARED_SERVER = SharedPrefectServer()


def with_prefect_api(env: dict[str, str], ephemeral: bool = False) -> dict[str, str]:
    """``env`` pointed at the session's shared Prefect server, or (``ephemeral``, or no shared server) with no
    ``PREFECT_API_URL``, so the process starts its own temporary server as a user's ``kept run`` does.

    Why: a temporary server costs every ``kept`` process ~6 s of start-up (11.0 s against 4.8 s for a cached
    default run); the smoke run that builds the session's store stays ephemeral, so that path is still tested.
    """
    env = dict(env)
    shared = None if ephemeral else SHARED_SERVER.url()
    if shared:
        env["PREFECT_API_URL"] = shared
    else:
        env.pop("PREFECT_API_URL", None)
    return env


def _env(store: Path, prefect_home: Path, ephemeral: bool = False) -> dict[str, str]:
    env = {**os.environ, "KEPT_ARTIFACTS": str(store), "PREFECT_HOME": str(prefect_home), "PYTHONUNBUFFERED": "1"}
    return with_prefect_api(env, ephemeral)


def kept(store: Path, prefect_home: Path, *args: str, check: bool = True, timeout: int = 600,
         ephemeral: bool = False) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "flows.cli", *args[:1], *(["--config", str(SMOKE)] if args[0] in CONFIGURED_COMMANDS else []), *args[1:]]
    proc = subprocess.run(cmd, env=_env(store, prefect_home, ephemeral), cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"kept {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}")
    return proc


def last_run(store: Path) -> dict[str, dict]:
    run = json.loads((store / "_runs" / "latest.json").read_text())
    return {s["stage"]: s for s in run["stages"]}


def statuses(store: Path) -> dict[str, str]:
    return {s: r["status"] for s, r in last_run(store).items()}


def assert_store_whole(store: Path) -> None:
    from kept_lib.engine.store import ArtifactStore

    st = ArtifactStore(store)
    manifests = list(st.iter_manifests())
    assert manifests
    for m in manifests:
        assert st.check(m["stage"], m["key"], deep=True) is None, (m["stage"], m["key"])

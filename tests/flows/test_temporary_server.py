"""The temporary Prefect server `kept run` starts before importing Prefect (flows/temporary_server.py): the same
launch as Prefect's own, a port taken meanwhile retried, a server that dies named in one line, nothing left
running after a run."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from flows import temporary_server
from flows.temporary_server import SERVER_ENV, ServerStartError, TemporaryPrefectServer, server_command


def test_the_launch_is_prefects_own(monkeypatch):
    """Command line, environment and port range equal Prefect's SubprocessASGIServer's (a Prefect upgrade that
    changes its launch fails here, not in a user's run)."""
    from prefect.server.api import server as prefect_server

    launched = {}

    def record(args, env=None, **kwargs):
        launched.update(args=args, env=env)
        return None

    monkeypatch.setattr(prefect_server.subprocess, "Popen", record)
    prefect_server.SubprocessASGIServer(port=8123)._run_uvicorn_command()
    prefect_server.SubprocessASGIServer._instances.pop(8123, None)
    assert server_command(8123) == launched["args"]
    assert SERVER_ENV.items() <= launched["env"].items()
    assert temporary_server.PORT_RANGE == prefect_server.SubprocessASGIServer._port_range


FAKE_SERVER = textwrap.dedent("""
    import http.server, pathlib, sys
    port, marker, first_exit = int(sys.argv[1]), pathlib.Path(sys.argv[2]), int(sys.argv[3])
    launches = int(marker.read_text()) + 1 if marker.exists() else 1
    marker.write_text(str(launches))
    if launches == 1 and first_exit:
        sys.exit(first_exit)

    class Health(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200 if self.path == "/api/health" else 404)
            self.end_headers()

        def log_message(self, *args):
            pass

    http.server.HTTPServer(("127.0.0.1", port), Health).serve_forever()
""")


@pytest.fixture
def fake_server(tmp_path, monkeypatch):
    """``server_command`` replaced by a tiny HTTP server; ``first_exit``: the status its first launch exits with."""
    script, marker = tmp_path / "fake_server.py", tmp_path / "launches"
    script.write_text(FAKE_SERVER)

    def use(first_exit: int = 0) -> None:
        monkeypatch.setattr(temporary_server, "server_command",
                            lambda port: [sys.executable, str(script), str(port), str(marker), str(first_exit)])

    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    use.launches = lambda: int(marker.read_text()) if marker.exists() else 0  # type: ignore[attr-defined]
    return use


def test_a_port_taken_meanwhile_is_retried_on_another(fake_server, monkeypatch):
    fake_server(first_exit=temporary_server.PORT_TAKEN_EXIT_CODE)
    server = TemporaryPrefectServer()
    monkeypatch.setenv("PREFECT_API_URL", server.api_url)
    try:
        server.wait_until_up(timeout_s=60)
        assert fake_server.launches() == 2 and os.environ["PREFECT_API_URL"] == server.api_url
    finally:
        server.stop()


def test_a_server_that_exits_is_named_in_one_line(fake_server):
    fake_server(first_exit=1)
    server = TemporaryPrefectServer()
    with pytest.raises(ServerStartError, match=r"exited with status 1 before it answered on http://127\.0\.0\.1:\d+/api$"):
        server.wait_until_up(timeout_s=60)
    server.stop()


def test_stop_ends_the_process_and_may_be_repeated(fake_server):
    fake_server()
    server = TemporaryPrefectServer()
    process = server.process
    server.wait_until_up(timeout_s=60)
    server.stop()
    assert process is not None and process.poll() is not None
    server.stop()


def test_a_configured_server_or_switched_off_temporary_servers_start_nothing(monkeypatch):
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:9/api")
    assert temporary_server.start_unless_configured() is None
    monkeypatch.delenv("PREFECT_API_URL")
    monkeypatch.setenv("PREFECT_HOME", "/nonexistent-prefect-home")
    monkeypatch.setenv("PREFECT_SERVER_EPHEMERAL_ENABLED", "false")
    assert temporary_server.start_unless_configured() is None


@pytest.mark.slow
@pytest.mark.prefect
def test_a_run_without_a_server_uses_its_own_and_leaves_nothing_running(tmp_path):
    """`kept -v run` with no server configured: the run computes through Prefect on the server kept started
    (Prefect's own launcher, which logs "Starting temporary server", never runs), and no process is left."""
    from _inprocess import ASSETS, NO_DELAY, TOY
    from _smoke import REPO

    from flows.reaper import _processes, descendants

    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env.update({"PYTHONPATH": os.pathsep.join([str(ASSETS), str(REPO)]), "KEPT_ARTIFACTS": str(tmp_path / "store"),
                "PREFECT_HOME": str(tmp_path / "prefect-home")})
    proc = subprocess.Popen([sys.executable, "-m", "flows.cli", "-v", "run", "--pipeline", TOY, *NO_DELAY], env=env,
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, out[-3000:]
    assert "3 computed" in out and "Starting temporary server" not in out
    assert not descendants({proc.pid}, _processes())
    assert (tmp_path / "prefect-home").is_dir()  # the server's database is the run's PREFECT_HOME, as Prefect's

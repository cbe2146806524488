"""Failures a user causes outside kept's own input (issue 37 point 4): a configured Prefect server that is
down, and a reader that closes the pipe early (`kept config | head`). One line or silence, never a traceback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
from _inprocess import ASSETS, NO_DELAY, TOY, build_toy_store, isolate_env, kept_main, stage_lines
from _smoke import free_port

import flows.commands.run

REPO = Path(__file__).parents[2]


class FlowStarted(Exception):
    """Raised instead of running a Prefect flow: the run went the Prefect way."""


def _dead_url() -> str:
    """An API URL on a local port nothing listens on (bound, then closed: refused at once)."""
    return f"http://127.0.0.1:{free_port()}/api"


@pytest.fixture
def toy(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ASSETS))
    store = tmp_path / "store"
    keys = build_toy_store(store)
    isolate_env(monkeypatch, store, tmp_path / "prefect-home")
    monkeypatch.chdir(tmp_path)

    def no_flow(*args, **kwargs):
        raise FlowStarted

    monkeypatch.setattr(flows.commands.run, "_run_flow", no_flow)
    return store, keys


def test_a_fully_cached_run_needs_no_server_even_when_one_is_configured_and_down(toy, capfd, monkeypatch):
    store, keys = toy
    url = _dead_url()
    monkeypatch.setenv("PREFECT_API_URL", url)
    rc, out, err = kept_main(capfd, "run", "--pipeline", TOY, *NO_DELAY)  # FlowStarted if it went to Prefect
    assert rc == 0, err
    assert stage_lines(err) == {stage: "reused" for stage in keys}
    assert f"Prefect server at {url} does not answer" in err and "Traceback" not in err
    run = json.loads((store / "_runs" / "latest.json").read_text())
    assert run["status"] == "completed" and [s["status"] for s in run["stages"]] == ["reused"] * len(keys)


@pytest.mark.parametrize("extra", [["double.factor=3"], ["--force", "double"], ["--prefect"]])
def test_a_run_that_needs_the_down_server_is_one_line_naming_it_and_the_ways_out(toy, capfd, monkeypatch, extra):
    store, _ = toy
    url = _dead_url()
    monkeypatch.setenv("PREFECT_API_URL", url)
    runs = store / "_runs"  # build_toy_store records no run
    rc, out, err = kept_main(capfd, "run", "--pipeline", TOY, *NO_DELAY, *extra)  # no FlowStarted: refused first
    assert rc == 2
    errors = [line for line in err.splitlines() if line.startswith("kept: ") and "planned" not in line]
    assert len(errors) == 1, err
    assert url in errors[0] and "PREFECT_API_URL" in errors[0]
    assert "prefect server start" in errors[0] and "unset" in errors[0]  # the two ways out
    assert "Traceback" not in err and out == ""
    assert not runs.exists() or not any(runs.iterdir())  # nothing recorded for a run that did not start


def test_a_down_server_set_in_the_active_profile_is_named_with_its_file(toy, capfd, monkeypatch, tmp_path):
    url = _dead_url()
    home = Path(os.environ["PREFECT_HOME"])
    home.mkdir(parents=True, exist_ok=True)
    (home / "profiles.toml").write_text(f'active = "team"\n[profiles.team]\nPREFECT_API_URL = "{url}"\n')
    rc, out, err = kept_main(capfd, "run", "--pipeline", TOY, *NO_DELAY, "double.factor=5")
    assert rc == 2 and url in err and "profile 'team'" in err and str(home / "profiles.toml") in err


class _Health(BaseHTTPRequestHandler):
    def do_GET(self):  # noqa: N802 - http.server's name
        self.send_response(200 if self.path == "/api/health" else 404)
        self.end_headers()
        self.wfile.write(b"true")

    def log_message(self, *args):  # keep the test's output clean
        pass


def test_a_server_that_answers_gets_the_run_even_when_everything_is_cached(toy, capfd, monkeypatch):
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Health)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        monkeypatch.setenv("PREFECT_API_URL", f"http://127.0.0.1:{server.server_address[1]}/api")
        with pytest.raises(FlowStarted):  # recorded by that server, as before
            kept_main(capfd, "run", "--pipeline", TOY, *NO_DELAY)
    finally:
        server.shutdown()
        server.server_close()


def _kept_into_closed_pipe(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    """``kept ARGS`` with stdout a pipe whose reader is gone before the first write (``| head`` that has
    already read its lines): every write to stdout fails with EPIPE."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(ASSETS)]),
           "KEPT_ARTIFACTS": str(tmp_path / "store"), "PREFECT_HOME": str(tmp_path / "prefect-home")}
    env.pop("PREFECT_API_URL", None)
    try:
        return subprocess.run([sys.executable, "-m", "flows.cli", *args], stdout=write_end, stderr=subprocess.PIPE,
                              env=env, cwd=tmp_path, text=True, timeout=120)
    finally:
        os.close(write_end)


def test_a_closed_pipe_ends_config_show_json_and_lineage_quietly_with_exit_0(tmp_path):
    build_toy_store(tmp_path / "store")  # with NO_DELAY: the artifacts show and lineage name below
    for args in (["config", "--pipeline", TOY], ["show", "double", "--json", "--pipeline", TOY, *NO_DELAY],
                 ["lineage", "total", "--pipeline", TOY, *NO_DELAY], ["artifacts"]):
        done = _kept_into_closed_pipe(tmp_path, *args)
        assert (done.returncode, done.stderr) == (0, ""), (args, done.stderr)

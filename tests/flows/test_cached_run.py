"""A fully cached `kept run` (issue 18 point 9, issue 21 point 3): recorded without starting Prefect when
no server is configured, and printed as one line per stage, the headline and the result's path."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from _inprocess import ASSETS, NO_DELAY, TOY, build_toy_store, isolate_env, kept_main, stage_lines

import flows.commands.run
from flows.prefect_api import prefect_api_configured


class FlowStarted(Exception):
    """Raised instead of running a Prefect flow: the run went the Prefect way."""


@pytest.fixture
def toy(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ASSETS))
    store, home = tmp_path / "store", tmp_path / "prefect-home"
    keys = build_toy_store(store)
    isolate_env(monkeypatch, store, home)

    def no_flow(*args, **kwargs):
        raise FlowStarted

    monkeypatch.setattr(flows.commands.run, "_run_flow", no_flow)
    return store, keys


def test_a_fully_cached_run_is_recorded_without_prefect(toy, capfd):
    store, keys = toy
    rc, out, err = kept_main(capfd, "run", "--pipeline", TOY, *NO_DELAY)  # FlowStarted if it went through Prefect
    assert rc == 0, err
    assert stage_lines(err) == {stage: "reused" for stage in keys}
    run = json.loads((store / "_runs" / "latest.json").read_text())
    assert run["status"] == "completed" and run["finished"]
    assert [(s["stage"], s["key"], s["status"]) for s in run["stages"]] == [(s, k, "reused") for s, k in keys.items()]
    assert (store / "_runs" / f"{run['run_id']}.json").is_file()


def test_a_cached_rerun_prints_one_line_per_stage_then_the_result_path(toy, capfd):
    store, keys = toy
    rc, out, err = kept_main(capfd, "run", "--pipeline", TOY, *NO_DELAY)
    assert rc == 0, err
    lines = (err + out).splitlines()
    assert len(lines) <= len(keys) + 5, lines  # planned, per stage, the run, the headline, the path
    assert "total: total 20" in err  # the last stage's headline number (sum of 2 * range(5))
    last = out.splitlines()[-1]
    assert Path(last) == store / "total" / keys["total"] and Path(last).is_dir()


@pytest.mark.parametrize("change", ["force", "missing", "damaged", "server", "asked"])
def test_anything_to_compute_or_a_configured_server_goes_through_prefect(toy, capfd, monkeypatch, change):
    store, keys = toy
    extra = []
    if change == "force":
        extra = ["--force", "double"]
    elif change == "missing":
        extra = ["double.factor=3"]  # a new key for double and total
    elif change == "damaged":
        (store / "double" / keys["double"] / "values.json").write_text("[]")  # wrong size
    elif change == "server":  # a server that answers: the Prefect run must be recorded there
        monkeypatch.setattr("flows.prefect_api.prefect_api_answers", lambda url, timeout=0: True)
        monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:9/api")
    else:
        extra = ["--prefect"]
    with pytest.raises(FlowStarted):
        kept_main(capfd, "run", "--pipeline", TOY, *NO_DELAY, *extra)


def test_a_server_named_in_the_active_profile_counts_as_configured(tmp_path, monkeypatch):
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.delenv("PREFECT_PROFILE", raising=False)
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    assert not prefect_api_configured()
    (tmp_path / "profiles.toml").write_text('active = "team"\n[profiles.team]\nPREFECT_API_URL = "http://srv:4200/api"\n')
    assert prefect_api_configured()
    monkeypatch.setenv("PREFECT_PROFILE", "ephemeral")
    assert not prefect_api_configured()
    (tmp_path / "prefect.toml").write_text('[api]\nurl = "http://srv:4200/api"\n')
    assert prefect_api_configured()

"""`kept` called in the test process (no 6-20 s interpreter and Prefect start-up per call), for tests that
kill nothing and run nothing concurrently; and a toy store built without Prefect.

The CLI sets environment variables (KEPT_ARTIFACTS, Prefect and Hugging Face defaults); ``isolate_env``
registers every one of them with ``monkeypatch`` first, so each test's changes are undone after it.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

# Imported now, at collection: Prefect's console handler keeps the sys.stderr it first sees, and a stream
# that ``capfd`` swaps in for one test is closed after it.
import prefect  # noqa: F401

ASSETS = Path(__file__).parents[1] / "assets"
TOY = "toy_kept.graph:TOY"
NO_DELAY = ("source.delay_s=0", "double.delay_s=0", "total.delay_s=0")  # toy stages that take no time

# Every variable flows/cli.py, flows/commands/ and flows/prefect_env.py may set.
CLI_ENV = ("KEPT_ARTIFACTS", "PREFECT_HOME", "PREFECT_API_URL", "DO_NOT_TRACK", "PREFECT_SERVER_ANALYTICS_ENABLED",
           "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "PREFECT_LOGGING_LEVEL", "PREFECT_SERVER_API_HOST",
           "HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE", "PREFECT_SERVER_EPHEMERAL_ENABLED",
           "PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL", "HF_HUB_DISABLE_PROGRESS_BARS", "TRANSFORMERS_VERBOSITY")


def isolate_env(monkeypatch, store: Path, prefect_home: Path, api_url: str | None = None) -> None:
    for name in CLI_ENV:
        if name in os.environ:
            monkeypatch.setenv(name, os.environ[name])  # restored to this value after the test
        else:
            monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("KEPT_ARTIFACTS", str(store))
    monkeypatch.setenv("PREFECT_HOME", str(prefect_home))
    if api_url:
        monkeypatch.setenv("PREFECT_API_URL", api_url)
    else:
        monkeypatch.delenv("PREFECT_API_URL", raising=False)


def kept_main(capfd, *argv: str, api_url: str | None = None) -> tuple[int, str, str]:
    """``kept ARGV`` in this process: (exit code, stdout, stderr). With ``api_url``, Prefect (already
    imported by an earlier test, so deaf to the environment) is pointed at that server too."""
    from flows.cli import main

    capfd.readouterr()  # drop what came before
    settings = contextlib.nullcontext()
    if api_url:
        from prefect.settings import PREFECT_API_URL, temporary_settings

        settings = temporary_settings({PREFECT_API_URL: api_url})
    with settings:
        try:
            rc = main(list(argv))
        except SystemExit as e:  # argparse and the CLI's own `raise SystemExit("kept: ...")`
            rc = e.code if isinstance(e.code, int) else 2
            if not isinstance(e.code, int) and e.code:
                print(e.code, file=__import__("sys").stderr)
    out, err = capfd.readouterr()
    return rc, out, err


def build_toy_store(store: Path, overrides: tuple[str, ...] = NO_DELAY) -> dict[str, str]:
    """Compute every planned toy stage straight through kept_lib (no Prefect): stage -> key (the keys
    `kept run --pipeline toy_kept.graph:TOY OVERRIDES` plans)."""
    from kept_lib.engine.dag import load_definition, plan, run_planned_stage
    from kept_lib.engine.store import ArtifactStore

    definition = load_definition(TOY)
    cfg = definition.load_config([], list(overrides))
    keys = {}
    for stage in plan(definition.graph, cfg).stages:
        run_planned_stage(ArtifactStore(store), stage, cfg, show_progress=False)
        keys[stage.name] = stage.key
    return keys


def toy_store_blocked_on_double(store: Path) -> int:
    """A toy store with ``source`` built and ``double``'s key lock held by this process (as if another process
    were computing it): a `kept run` of the toy then blocks on that lock. Returns the lock's fd (close it to
    release the lock)."""
    import fcntl

    from kept_lib.engine.dag import load_definition, plan, run_planned_stage
    from kept_lib.engine.store import ArtifactStore

    definition = load_definition(TOY)
    cfg = definition.load_config([], list(NO_DELAY))
    the_plan = plan(definition.graph, cfg)
    run_planned_stage(ArtifactStore(store), the_plan.get("source"), cfg, show_progress=False)
    locks = store / "double" / ".locks"
    locks.mkdir(parents=True)
    held = os.open(locks / f"{the_plan.get('double').key}.lock", os.O_CREAT | os.O_RDWR)
    fcntl.flock(held, fcntl.LOCK_EX)
    return held


def recorded_stages(record: Path) -> list[str]:
    """The stages a run record (``_runs/latest.json``) lists as finished; [] while it is absent or being replaced.
    The record is written when the run starts too, and its command line names stages (``source.delay_s=0``):
    a test waiting for a stage to finish reads the list, not the text."""
    import json

    try:
        return [s["stage"] for s in json.loads(record.read_text())["stages"]]
    except (OSError, ValueError, KeyError, TypeError):
        return []


def stage_lines(console: str) -> dict[str, str]:
    """stage -> status of the one-line-per-stage console output (kept_lib/engine/execute.py ``stage_line``)."""
    import re

    return {m[1]: m[3] for m in re.finditer(r"^  (\S+)\s+([0-9a-f]{12})  (\S+)\s+[\d.]+ s$", console, re.M)}

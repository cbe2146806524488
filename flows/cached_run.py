"""A run whose every planned stage is already whole in the store: recorded without starting Prefect.

Starting Prefect costs a new ``kept`` process 2 s of imports and 4-8 s of temporary server start and
stop, for nothing to orchestrate when every artifact is already there. So when

- every planned stage's artifact is whole in the store (``ArtifactStore.check``, the test the stage task
  itself makes before it reuses an artifact),
- nothing is forced, and
- no Prefect server is configured (``prefect_api_configured``): with one, the run goes through Prefect
  as always so the server records it; a configured server that does not answer is not needed either
  (flows/cli.py says so in one line, and refuses in one line a run that has something to compute),

`kept run` writes the run record (``_runs/<id>.json``, every stage "reused") and prints the stage lines
itself. Anything else (a stage to compute, a damaged artifact, ``--force``) goes through the Prefect
flow. This module imports no Prefect.
"""

from __future__ import annotations

import os
import time
import tomllib
from pathlib import Path
from typing import Any

from flows.console import report_stage
from kept_lib.engine.dag import Plan
from kept_lib.engine.lineage import RunRecord, config_digest
from kept_lib.engine.store import ArtifactRef, ArtifactStore


# How long `kept` waits for a configured Prefect server to answer before saying it is down: a stopped
# local server refuses at once; this bounds a host that drops the connection.
API_PROBE_TIMEOUT_S = 5.0


def configured_prefect_api() -> tuple[str, str] | None:
    """The server Prefect would talk to, and where that is set: ``PREFECT_API_URL`` in the environment, in the
    active profile of ``$PREFECT_HOME/profiles.toml``, or in ``prefect.toml`` of the working directory.

    Returns:
        (url, where it is set, for a message), or None: no server of the user's (Prefect starts its own).
    """
    if url := os.environ.get("PREFECT_API_URL"):
        return url, "PREFECT_API_URL in the environment"
    home = Path(os.environ.get("PREFECT_HOME") or "~/.prefect").expanduser()
    try:
        profiles = tomllib.loads((home / "profiles.toml").read_text(encoding="utf-8"))
        active = os.environ.get("PREFECT_PROFILE") or profiles.get("active", "ephemeral")
        profile = profiles.get("profiles", {}).get(active, {})
        if isinstance(profile, dict) and (url := profile.get("PREFECT_API_URL")):
            return str(url), f"PREFECT_API_URL of profile {active!r} in {home / 'profiles.toml'}"
    except (OSError, tomllib.TOMLDecodeError, AttributeError):
        pass
    try:
        local = tomllib.loads(Path("prefect.toml").read_text(encoding="utf-8"))
        if url := (local.get("api") or {}).get("url"):
            return str(url), f"api.url in {Path('prefect.toml').resolve()}"
    except (OSError, tomllib.TOMLDecodeError, AttributeError):
        pass
    return None


def prefect_api_configured() -> bool:
    """Whether Prefect would talk to a server of the user's (``configured_prefect_api``)."""
    return configured_prefect_api() is not None


def prefect_api_answers(url: str, timeout: float = API_PROBE_TIMEOUT_S) -> bool:
    """Whether anything answers HTTP at ``<url>/health``. Any HTTP status counts as an answer: a server that
    refuses us (a workspace without its key) is up, and Prefect's own error then says what it wants."""
    import urllib.error
    import urllib.request

    try:
        urllib.request.urlopen(url.rstrip("/") + "/health", timeout=timeout).close()
    except urllib.error.HTTPError:
        return True
    except (OSError, ValueError):  # refused, unreachable, timed out (URLError is an OSError); not a URL
        return False
    return True


def api_down_message(url: str, where: str) -> str:
    """One line for a configured server that does not answer: the URL, where it is set, the two ways out."""
    return (f"the Prefect server at {url} ({where}) does not answer: start it (`prefect server start`), "
            f"or unset that setting so that kept runs on a temporary server of its own")


def run_if_all_cached(the_plan: Plan, cfg: Any, command: str, force: list[str] | tuple[str, ...] = (),
                      record_on_server: bool | None = None, config_files: list[str] | tuple[str, ...] = (),
                      overrides: list[str] | tuple[str, ...] = ()) -> dict | None:
    """Record a run of ``the_plan`` if every stage is whole in the store; else None (the caller runs Prefect).

    Args:
        record_on_server: the run must reach the Prefect server (so None is returned); None: whether one is
            configured. The caller passes False for a configured server that does not answer: a run with
            nothing to compute needs no server.
        config_files, overrides: what the config was made of, for the run record (``kept runs``).

    Returns:
        the flows' result dict (``run_id``, ``store_root``, ``stages``: name -> ArtifactRef dump), or None.
    """
    if record_on_server is None:
        record_on_server = prefect_api_configured()
    if force or not the_plan.stages or record_on_server:
        return None
    store = ArtifactStore.for_config(cfg)
    checked: list[tuple[str, str, float]] = []
    for planned in the_plan.stages:
        started = time.perf_counter()
        if store.check(planned.name, planned.key) is not None:
            return None  # something to compute or repair: that is the flow's job
        checked.append((planned.name, planned.key, time.perf_counter() - started))
    record = RunRecord(store=store, command=command, config_digest=config_digest(cfg.model_dump(mode="json")),
                       config_files=[str(f) for f in config_files], overrides=list(overrides))
    refs: dict[str, dict] = {}
    for name, key, seconds in checked:
        record.stages.append({"stage": name, "key": key, "status": "reused", "seconds": round(seconds, 3)})
        refs[name] = ArtifactRef(stage=name, key=key, status="reused").model_dump()
        report_stage(name, key, "reused", seconds)
    record.finish("completed")  # one write: nothing ran that a crash could interrupt
    return {"run_id": record.run_id, "store_root": str(store.root), "stages": refs}

"""A run whose every planned stage is already whole in the store: recorded without starting Prefect.

Starting Prefect costs a new ``kept`` process 2 s of imports and 4-8 s of temporary server start and
stop, for nothing to orchestrate when every artifact is already there. So when

- every planned stage's artifact is whole in the store (``ArtifactStore.check``, the test the stage task
  itself makes before it reuses an artifact),
- nothing is forced, and
- no Prefect server is configured (``prefect_api_configured``): with one, the run goes through Prefect
  as always so the server records it,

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


def prefect_api_configured() -> bool:
    """Whether Prefect would talk to a server of the user's: ``PREFECT_API_URL`` in the environment, in the
    active profile of ``$PREFECT_HOME/profiles.toml``, or in ``prefect.toml`` of the working directory."""
    if os.environ.get("PREFECT_API_URL"):
        return True
    home = Path(os.environ.get("PREFECT_HOME") or "~/.prefect").expanduser()
    try:
        profiles = tomllib.loads((home / "profiles.toml").read_text(encoding="utf-8"))
        active = os.environ.get("PREFECT_PROFILE") or profiles.get("active", "ephemeral")
        if profiles.get("profiles", {}).get(active, {}).get("PREFECT_API_URL"):
            return True
    except (OSError, tomllib.TOMLDecodeError):
        pass
    try:
        local = tomllib.loads(Path("prefect.toml").read_text(encoding="utf-8"))
        return bool(local.get("api", {}).get("url"))
    except (OSError, tomllib.TOMLDecodeError):
        return False


def run_if_all_cached(the_plan: Plan, cfg: Any, command: str, force: list[str] | tuple[str, ...] = ()) -> dict | None:
    """Record a run of ``the_plan`` if every stage is whole in the store; else None (the caller runs Prefect).

    Returns:
        the flows' result dict (``run_id``, ``store_root``, ``stages``: name -> ArtifactRef dump), or None.
    """
    if force or not the_plan.stages or prefect_api_configured():
        return None
    store = ArtifactStore.for_config(cfg)
    checked: list[tuple[str, str, float]] = []
    for planned in the_plan.stages:
        started = time.perf_counter()
        if store.check(planned.name, planned.key) is not None:
            return None  # something to compute or repair: that is the flow's job
        checked.append((planned.name, planned.key, time.perf_counter() - started))
    record = RunRecord(store=store, command=command, config_digest=config_digest(cfg.model_dump(mode="json")))
    refs: dict[str, dict] = {}
    for name, key, seconds in checked:
        record.stages.append({"stage": name, "key": key, "status": "reused", "seconds": round(seconds, 3)})
        refs[name] = ArtifactRef(stage=name, key=key, status="reused").model_dump()
        report_stage(name, key, "reused", seconds)
    record.finish("completed")  # one write: nothing ran that a crash could interrupt
    return {"run_id": record.run_id, "store_root": str(store.root), "stages": refs}

"""Helpers of the end-to-end tests on the smoke world (tests/assets/smoke.yaml): `kept` as a subprocess,
run records, store checks. The fixtures that use them are in tests/flows/conftest.py."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).parents[2]
SMOKE = REPO / "tests" / "assets" / "smoke.yaml"
STAGES = ["dataset", "split", "clips", "encoder", "kb", "retrieve", "backbone", "stage_a", "stage_b", "stage_c",
          "predict", "baselines", "evaluate"]


def _env(store: Path, prefect_home: Path) -> dict[str, str]:
    env = {**os.environ, "KEPT_ARTIFACTS": str(store), "PREFECT_HOME": str(prefect_home), "PYTHONUNBUFFERED": "1"}
    env.pop("PREFECT_API_URL", None)
    return env


def kept(store: Path, prefect_home: Path, *args: str, check: bool = True, timeout: int = 600) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "flows.cli", *args[:1], *(["--config", str(SMOKE)] if args[0] == "run" else []), *args[1:]]
    proc = subprocess.run(cmd, env=_env(store, prefect_home), cwd=REPO, capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"kept {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}")
    return proc


def last_run(store: Path) -> dict[str, dict]:
    run = json.loads((store / "_runs" / "latest.json").read_text())
    return {s["stage"]: s for s in run["stages"]}


def statuses(store: Path) -> dict[str, str]:
    return {s: r["status"] for s, r in last_run(store).items()}


def assert_store_whole(store: Path) -> None:
    from kept_lib.store import ArtifactStore

    st = ArtifactStore(store)
    manifests = list(st.iter_manifests())
    assert manifests
    for m in manifests:
        assert st.check(m["stage"], m["key"], deep=True) is None, (m["stage"], m["key"])

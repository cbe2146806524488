"""Wall time of a fully cached `kept run` in a new process, as a ratio to `kept plan` (issue 18, point 9).

    .venv/bin/python bench/bench_cached_rerun.py                          # smoke world, a store of its own
    .venv/bin/python bench/bench_cached_rerun.py --config '' --store artifacts   # the default config's store
    .venv/bin/python bench/bench_cached_rerun.py --with-server            # also through a running Prefect server

Both commands run as fresh processes with the same environment, so the ratio cancels the machine's speed
and load (Python start-up and imports are in both). If the store lacks a planned stage, one `kept run`
(not timed) builds it first; every timed run must then reuse all stages, which the bench checks in the
run record. A cached run with no Prefect server configured starts no Prefect (flows/commands/run.py `_run_if_stored`, kept_lib/engine/execute.py `stored_plan`);
``--with-server`` times the Prefect path too, against a server started once for all its runs (as
`prefect server start` would be). The machine's load (`uptime`) is printed before and after: on a
shared 2-core machine the absolute figures move a lot, the ratio much less.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "tests" / "assets" / "smoke.yaml"
BUDGET_S, AIM_S = 15.0, 5.0  # issue 18, point 9


def load() -> str:
    """`uptime`'s load averages (1, 5, 15 min)."""
    return "load average %.2f, %.2f, %.2f" % os.getloadavg()


def kept(env: dict[str, str], *args: str) -> float:
    """Wall seconds of one `kept ARGS` process (fails loudly if it fails)."""
    started = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "flows.cli", *args], env=env, cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        raise SystemExit(f"kept {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return wall


def latest_run(store: Path) -> dict:
    return json.loads((store / "_runs" / "latest.json").read_text())


def timed_reruns(env: dict[str, str], config_args: list[str], store: Path, repeats: int) -> list[float]:
    walls = []
    for _ in range(repeats):
        walls.append(kept(env, "run", *config_args))
        run = latest_run(store)
        statuses = {s["status"] for s in run["stages"]}
        if statuses != {"reused"}:
            raise SystemExit(f"a timed rerun was not fully cached: {statuses}")
    return walls


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(SMOKE), help="config file ('' for the embedded default)")
    ap.add_argument("--store", default=None, help="artifact store (default: a temporary one)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--with-server", action="store_true", help="also time reruns through a running Prefect server")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="kept-bench-cached-"))
    store = Path(args.store).resolve() if args.store else tmp / "store"
    env = {**os.environ, "KEPT_ARTIFACTS": str(store), "PREFECT_HOME": str(tmp / "prefect-home"),
           "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    env.pop("PREFECT_API_URL", None)
    config_args = ["--config", args.config] if args.config else []

    print(f"before: {load()} ({os.cpu_count()} CPUs)")
    built = kept(env, "run", *config_args)  # builds what is missing; a no-op on a complete store
    print(f"store {store}: first run {built:.1f} s")
    plans = [kept(env, "plan", *config_args) for _ in range(args.repeats)]
    reruns = timed_reruns(env, config_args, store, args.repeats)
    rows = [("kept plan", plans), ("kept run, all cached, no server", reruns)]
    if args.with_server:
        from prefect.server.api.server import SubprocessASGIServer
        from prefect.settings import PREFECT_HOME, temporary_settings

        server = SubprocessASGIServer()
        with temporary_settings({PREFECT_HOME: str(tmp / "server-home")}):
            server.start(timeout=180)
        try:
            served = timed_reruns({**env, "PREFECT_API_URL": server.api_url}, config_args, store, args.repeats)
            rows.append(("kept run, all cached, running Prefect server", served))
        finally:
            server.stop()
    print(f"after: {load()}")
    plan_median = statistics.median(plans)
    print(f"\n| command ({args.repeats} fresh processes) | median wall (s) | min | max | / kept plan |")
    print("| --- | --- | --- | --- | --- |")
    for label, walls in rows:
        median = statistics.median(walls)
        print(f"| {label} | {median:.2f} | {min(walls):.2f} | {max(walls):.2f} | {median / plan_median:.2f} |")
    median = statistics.median(reruns)
    print(f"\ncached rerun median {median:.2f} s: budget {BUDGET_S:.0f} s {'met' if median <= BUDGET_S else 'MISSED'}, "
          f"aim {AIM_S:.0f} s {'met' if median <= AIM_S else 'missed'}")


if __name__ == "__main__":
    main()

"""Prefect's per-task overhead in this pipeline's machinery, and the cost of a fully cached run.

    .venv/bin/python bench/bench_prefect_overhead.py [--stages 20]

Builds a chain of N no-op stages (the toy graph's `source` stage with delay 0, repeated), runs it once
through `kept run --prefect` (every stage computed), once more (every stage reused from the store, through
its Prefect task), and reports the per-stage wall time of each, next to a direct call of the same kept_lib code.

    .venv/bin/python bench/bench_prefect_overhead.py --recompute [--repeats 3]

The overhead of a one-stage recompute (`kept run --stage s1 --force s1`, what a researcher does after editing
one stage): the process's wall time minus the stage's own seconds, with no server (every process starts
Prefect's temporary server) and with a persistent `kept server start` (targets: <= 10 s and <= 2 s): its
first run, which imports Prefect and starts the warm process, and the runs after it, which the warm process
forks (flows/warm_process.py).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--stages", type=int, default=20)
    ap.add_argument("--recompute", action="store_true", help="measure a one-stage recompute with and without a server")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    if args.recompute:
        args.stages = 2
    tmp = Path(tempfile.mkdtemp(prefix="kept-bench-"))
    pkg = tmp / "chain_kept"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    stage_fns = "\n".join(
        f'@stage("s{i}", sections=("noop",))\ndef run_s{i}(ctx{", s" + str(i - 1) if i else ""}):\n'
        f'    ctx.write_json("x.json", {{"stage": ctx.stage}})\n    return {{}}\n\n'
        for i in range(args.stages)
    )
    (pkg / "stage.py").write_text("from kept_lib.engine.stage_api import stage\n\n\n" + stage_fns)
    chain = "\n".join(f"    s{i} = stage(run_s{i}{', s' + str(i - 1) if i else ''})" for i in range(args.stages))
    header = textwrap.dedent("""
        from pydantic import BaseModel, ConfigDict, Field
        from kept_lib.engine.run_config import RunConfig, StoreConfig
        from kept_lib.engine.dag import PipelineDefinition
        from chain_kept.stage import *  # noqa: F403

        class Noop(BaseModel):
            model_config = ConfigDict(extra="forbid")
            x: int = 0

        class ChainConfig(BaseModel):
            model_config = ConfigDict(extra="forbid")
            store: StoreConfig = Field(default_factory=StoreConfig)
            run: RunConfig = Field(default_factory=lambda: RunConfig(show_progress=False))
            noop: Noop = Field(default_factory=Noop)
    """)
    (pkg / "graph.py").write_text(header + f"\n\ndef chain(stage):\n{chain}\n\n\nCHAIN = PipelineDefinition.from_dag('chain', chain, ChainConfig)\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp), str(REPO)]), "KEPT_ARTIFACTS": str(tmp / "store"),
           "PREFECT_HOME": str(tmp / "prefect")}
    # --prefect: a cached rerun would otherwise skip Prefect altogether (flows/commands/run.py `_run_if_stored`, kept_lib/engine/execute.py `stored_plan`)
    cmd = [sys.executable, "-m", "flows.cli", "run", "--prefect", "--pipeline", "chain_kept.graph:CHAIN"]
    if args.recompute:
        return recompute_overhead(tmp, env, cmd, args.repeats)
    rows = []
    for label in ("first run (computed)", "second run (cached)"):
        t0 = time.perf_counter()
        subprocess.run(cmd, env=env, check=True, capture_output=True)
        wall = time.perf_counter() - t0
        run = json.loads((tmp / "store" / "_runs" / "latest.json").read_text())
        per_stage = [s["seconds"] for s in run["stages"]]
        rows.append((label, wall, sum(per_stage) / len(per_stage)))
    sys.path[:0] = [str(tmp), str(REPO)]
    from kept_lib.engine.config_loading import load_config
    from kept_lib.engine.dag import load_definition, plan, run_planned_stage
    from kept_lib.engine.store import ArtifactStore

    d = load_definition("chain_kept.graph:CHAIN")
    cfg = load_config(d.config_model)
    store = ArtifactStore(tmp / "direct")
    t0 = time.perf_counter()
    for st in plan(d.graph, cfg).stages:
        run_planned_stage(store, st, cfg, show_progress=False)
    direct = (time.perf_counter() - t0) / args.stages
    print(f"{args.stages} no-op stages, machine: {os.cpu_count()} CPUs")
    print("| run | process wall (s) | mean per stage (s) |")
    print("| --- | --- | --- |")
    for label, wall, per in rows:
        print(f"| {label} | {wall:.1f} | {per:.3f} |")
    print(f"| direct kept_lib call, no Prefect | - | {direct:.4f} |")


def recompute_overhead(tmp: Path, env: dict[str, str], cmd: list[str], repeats: int) -> None:
    import socket
    import statistics

    env = {k: v for k, v in env.items() if k != "PREFECT_API_URL"}
    env["KEPT_SERVER_HOME"] = str(tmp / "server-home")
    subprocess.run(cmd[:4] + cmd[5:], env=env, check=True, capture_output=True)  # build s0, s1 once (no Prefect)
    recompute = cmd[:4] + cmd[5:] + ["--stage", "s1", "--force", "s1"]

    def overheads(n: int = repeats) -> list[float]:
        out = []
        for _ in range(n):
            t0 = time.perf_counter()
            subprocess.run(recompute, env=env, check=True, capture_output=True)
            wall = time.perf_counter() - t0
            run = json.loads((tmp / "store" / "_runs" / "latest.json").read_text())
            # the stage's own work is its build time in the manifest; everything else (interpreter, Prefect's
            # flow and task runs, reusing s0, exit) is overhead
            built = [json.loads((tmp / "store" / s["stage"] / s["key"] / "manifest.json").read_text())["seconds"]
                     for s in run["stages"] if s["status"] in ("computed", "forced")]
            out.append(wall - sum(built))
        return out

    without = overheads()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = [sys.executable, "-m", "flows.cli", "server"]
    t0 = time.perf_counter()
    subprocess.run([*server, "start", "--port", str(port)], env=env, check=True, capture_output=True)
    started = time.perf_counter() - t0
    try:
        first = overheads(1)  # imports Prefect itself, and starts the warm process (flows/warm_process.py)
        log = tmp / "server-home" / "kept-warm.log"
        deadline = time.monotonic() + 120
        while not (log.exists() and "serving on" in log.read_text()):
            if time.monotonic() > deadline:
                raise SystemExit(f"the warm process did not start: {log}")
            time.sleep(0.5)
        time.sleep(2.0)  # its imports are over; the runs below do not share the CPU with them
        with_server = overheads()
        served = log.read_text().count(" running ")
    finally:
        subprocess.run([*server, "stop"], env=env, check=True, capture_output=True)
    load = os.getloadavg()[0]
    print(f"one-stage recompute overhead (`kept run --stage s1 --force s1`: wall time minus the forced stage's build seconds), {repeats} runs each; "
          f"machine: {os.cpu_count()} CPUs, 1-min load {load:.1f}")
    print("| mode | median (s) | min-max (s) | target |")
    print("| --- | --- | --- | --- |")
    print(f"| no server (a temporary Prefect server per process) | {statistics.median(without):.2f} | "
          f"{min(without):.2f}-{max(without):.2f} | <= 10 s |")
    print(f"| `kept server start` running: the first run (imports Prefect, starts the warm process) | {first[0]:.2f} | - | - |")
    print(f"| `kept server start` running: later runs (forked by the warm process) | {statistics.median(with_server):.2f} | "
          f"{min(with_server):.2f}-{max(with_server):.2f} | <= 2 s |")
    print(f"(`kept server start` itself took {started:.1f} s, once; the warm process ran {served} of the {repeats + 1} runs with it)")


if __name__ == "__main__":
    main()

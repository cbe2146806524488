"""Prefect's per-task overhead in this pipeline's machinery, and the cost of a fully cached run.

    .venv/bin/python bench/bench_prefect_overhead.py [--stages 20]

Builds a chain of N no-op stages (the toy graph's `source` stage with delay 0, repeated), runs it once
through `kept run --prefect` (every stage computed), once more (every stage reused from the store, through
its Prefect task), and reports the per-stage wall time of each, next to a direct call of the same kept_lib code.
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
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="kept-bench-"))
    pkg = tmp / "chain_kept"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    stage_fns = "\n".join(
        f'@stage("s{i}", sections=("noop",))\ndef run_s{i}(ctx{", s" + str(i - 1) if i else ""}):\n'
        f'    ctx.write_json("x.json", {{"stage": ctx.stage}})\n    return {{}}\n\n'
        for i in range(args.stages)
    )
    (pkg / "stage.py").write_text("from kept_lib.engine.context import stage\n\n\n" + stage_fns)
    chain = "\n".join(f"    s{i} = stage(run_s{i}{', s' + str(i - 1) if i else ''})" for i in range(args.stages))
    header = textwrap.dedent("""
        from pydantic import BaseModel, ConfigDict, Field
        from kept_lib.engine.config_loading import RunConfig, StoreConfig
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
    # --prefect: a cached rerun would otherwise skip Prefect altogether (flows/cached_run.py)
    cmd = [sys.executable, "-m", "flows.cli", "run", "--prefect", "--pipeline", "chain_kept.graph:CHAIN"]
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


if __name__ == "__main__":
    main()

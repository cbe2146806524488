"""Benchmark: the clips and kb (embedding) stages on Dask with 2 workers against 1 worker and sequential.

Run:
    .venv/bin/python bench/bench_dask.py                       # the demo store in /tmp/e2e2
    .venv/bin/python bench/bench_dask.py --store artifacts --repeats 2 --json bench/out/dask.json
    .venv/bin/python bench/bench_dask.py --stages clips --clips-world /tmp/kept_bench_clips_world   # trainval-sized

It calls the stage functions (``run_clips_stage``, ``run_kb_stage``) directly on the store's dataset,
split, clips and encoder artifacts through a ``StageContext`` whose ``map`` is a ``distributed`` client on
a LocalCluster (what ``DaskTaskRunner`` builds underneath, with the same cluster options as
``flows.runner.with_task_runner``): processes, one thread per worker, loopback. Outputs go to a temporary
folder, never into the store. Modes:

- ``sequential``: the default map (no sharding, one process, as ``kept run`` without Dask), torch's
  default thread count;
- ``sequential-1t``: the same with one torch thread (what each Dask worker uses);
- ``dask-1``: one worker, the same shards as ``dask-2`` (the map reports parallelism 2), so the only
  difference between the two Dask rows is the number of workers;
- ``dask-2``: two workers.

Each mode gets a fresh cluster and runs each stage ``--repeats`` times; the first clips run in a worker
includes loading the devkit tables there (cached in the worker process afterwards). The load average is
printed before and after, since the machine may be shared.

``--clips-world DIR`` times the clips stage on the metadata-only trainval-sized synthetic world of
bench/bench_clips.py (850 scenes, generated into DIR once) instead of the store's world, with the
default split and ``on_missing_image=ignore`` (that world has no images).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from kept_lib.engine.stage_api import ArtifactView, StageContext


class ClientMap:
    """``ctx.map`` over a ``distributed.Client``; ``parallelism`` decides the shard count."""

    def __init__(self, client, parallelism: int) -> None:
        self.client, self.parallelism = client, parallelism

    def __call__(self, fn, items):
        return self.client.gather(self.client.map(fn, list(items), pure=False))


def _only(store: Path, stage: str) -> ArtifactView:
    folders = sorted(p for p in (store / stage).iterdir() if (p / "manifest.json").is_file())
    if not folders:
        raise SystemExit(f"{store}/{stage} has no artifact")
    p = folders[-1]
    return ArtifactView(stage, p.name, p, json.loads((p / "manifest.json").read_text()))


def _time_stage(fn, stage: str, cfg, sections, parents, map_fn, out_root: Path) -> tuple[float, dict]:
    out = Path(tempfile.mkdtemp(dir=out_root, prefix=f"{stage}-"))
    ctx = StageContext(stage=stage, config=cfg, parents=parents, out_dir=out, sections=sections,
                       log=logging.getLogger("bench"), show_progress=False)
    if map_fn is not None:
        ctx.map = map_fn
    t0 = time.perf_counter()
    summary = fn(ctx)
    seconds = time.perf_counter() - t0
    shutil.rmtree(out)
    return seconds, summary


def _trainval_clips_job(world_dir: Path, out_root: Path):
    """(run_clips_stage, cfg, sections, parents) on bench_clips.py's metadata-only trainval world."""
    import sys
    from types import SimpleNamespace

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_clips import _world

    from kept_lib.clips.config import ClipsConfig, SplitConfig
    from kept_lib.clips.stage import run_clips_stage, run_split_stage

    root, version = _world(SimpleNamespace(dataroot=None, version=None, world_dir=str(world_dir)))
    ds = out_root / "dataset"
    ds.mkdir()
    (ds / "dataroot.json").write_text(json.dumps(
        {"dataroot": str(root), "relative": False, "version": version, "source": "nuscenes"}))
    dataset = ArtifactView("dataset", "bench", ds, {"stage": "dataset"})
    split_cfg = SplitConfig()
    split_out = out_root / "split"
    split_out.mkdir()
    run_split_stage(StageContext(stage="split", config=split_cfg, parents={"dataset": dataset}, out_dir=split_out,
                                 sections={"split": split_cfg}, show_progress=False))
    split = ArtifactView("split", "bench", split_out, {"stage": "split"})
    cfg = ClipsConfig(on_missing_image="ignore")
    return run_clips_stage, cfg, {"clips": cfg}, {"dataset": dataset, "split": split}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store", type=Path, default=Path("/tmp/e2e2"))
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--modes", default="sequential,sequential-1t,dask-1,dask-2")
    ap.add_argument("--clips-world", type=Path, default=None, help="time clips on bench_clips.py's trainval world")
    ap.add_argument("--stages", default="clips,kb")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    from distributed import Client, LocalCluster

    from kept_lib.clips.config import ClipsConfig
    from kept_lib.clips.stage import run_clips_stage
    from kept_lib.kb.config import KBConfig
    from kept_lib.kb.stage import run_kb_stage

    store = args.store
    out_root = Path(tempfile.mkdtemp(prefix="kept-bench-dask-"))
    jobs = {}
    if "kb" in args.stages or not args.clips_world:
        dataset, split, clips, encoder = (_only(store, s) for s in ("dataset", "split", "clips", "encoder"))
        clips_cfg = ClipsConfig.model_validate(clips.config.get("clips", {}))
        kb_cfg = KBConfig.model_validate({**_only(store, "kb").config.get("kb", {}), "ablation_strategies": []})
        jobs["clips"] = (run_clips_stage, clips_cfg, {"clips": clips_cfg}, {"dataset": dataset, "split": split})
        jobs["kb"] = (run_kb_stage, kb_cfg, {"kb": kb_cfg}, {"clips": clips, "encoder": encoder, "dataset": dataset})
    if args.clips_world:
        jobs["clips"] = _trainval_clips_job(args.clips_world, out_root)
    rows = []
    print(f"store {store}; load average before: {os.getloadavg()}; cpus {os.cpu_count()}")
    try:
        for mode in args.modes.split(","):
            cluster = client = None
            if mode.startswith("dask-"):
                workers = int(mode.split("-")[1])
                cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                       dashboard_address=None, host="127.0.0.1")
                client = Client(cluster)
                map_fn = ClientMap(client, parallelism=2)
            else:
                map_fn = None
                if mode == "sequential-1t":
                    import torch

                    torch.set_num_threads(1)
            try:
                for stage in args.stages.split(","):
                    fn, cfg, sections, parents = jobs[stage]
                    times = []
                    for r in range(args.repeats):
                        seconds, summary = _time_stage(fn, stage, cfg, sections, parents, map_fn, out_root)
                        times.append(seconds)
                        shards = summary.get("shards", summary.get("embed_shards"))
                        print(f"{mode:10s} {stage:5s} run {r + 1}: {seconds:7.2f} s  shards {shards}  "
                              f"load {os.getloadavg()[0]:.2f}", flush=True)
                    rows.append({"mode": mode, "stage": stage, "seconds": times, "best_s": min(times),
                                 "median_s": statistics.median(times), "shards": shards})
            finally:
                if client is not None:
                    client.close()
                    cluster.close()
    finally:
        shutil.rmtree(out_root, ignore_errors=True)
    print(f"load average after: {os.getloadavg()}")
    print("\n| stage | mode | best s | median s | shards | speed-up vs dask-1 | vs sequential |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        ref1 = next((x["best_s"] for x in rows if x["stage"] == r["stage"] and x["mode"] == "dask-1"), None)
        ref0 = next((x["best_s"] for x in rows if x["stage"] == r["stage"] and x["mode"] == "sequential"), None)
        s1 = f"{ref1 / r['best_s']:.2f}x" if ref1 else "-"
        s0 = f"{ref0 / r['best_s']:.2f}x" if ref0 else "-"
        print(f"| {r['stage']} | {r['mode']} | {r['best_s']:.2f} | {r['median_s']:.2f} | {r['shards']} | {s1} | {s0} |")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        report = {"store": str(store), "clips_world": str(args.clips_world or ""), "rows": rows,
                  "loadavg_after": os.getloadavg()}
        args.json.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()

"""The trainval-scale rehearsal (issue 35): every stage of the DAG at nuScenes v1.0-trainval's size, timed.

    python bench/scale.py                          # world (850 scenes, once) + rehearsal + store operations
    python bench/scale.py --scenes 200             # the same at another size (the cost curve's points)
    python bench/scale.py world --scenes 850       # only write the world (excluded from the rehearsal budget)
    python bench/scale.py dask --scenes 850        # the CPU-side stages once more on a 2-worker Dask cluster
    python bench/scale.py curve                    # fit the growth exponents, draw docs/images/scale_curve.png

``world``: the synthetic generator (kept_lib.synthetic) at N scenes x 40 keyframes, the val share of trainval
(150 of 850), agent_density 3.6 (~35 boxes per sample, as nuScenes), six 192x108 cameras and LIDAR_TOP, in
two processes; written once to ``<root>/world-N`` and reused (its facts in ``world.json`` there).

``run`` (the default): ``kept run -c configs/scale.yaml dataset.dataroot=<world>`` one stage at a time, in the
plan's order, each stage in its own process (``kept run --stage S``), so that each stage's peak RSS is its
own (``os.wait4``); the stage's own seconds come from the run record, the process's wall time (Prefect's
start-up included) beside them. A progress line per stage. Then the store operations, each in a new
process: ``kept plan``, a fully cached ``kept run`` (median of 3), ``kept verify``, ``kept lineage
evaluate``, ``kept gc`` (listing only); the store's size and file count; swap use before and after.

``dask``: the CPU-side stages (clips, kb, retrieve, baselines, evaluate; ``--only``) recomputed
(``--force``) with ``run.task_runner=dask`` (a LocalCluster of 2 workers), their files digests compared with
the sequential run's. ``restage --stages kb``: those stages measured again at this checkout's code (after a
change moved their keys), replacing their rows.

Writes ``bench/out/scale_<N>.json`` (and ``scale_<N>_dask.json``); ``curve`` reads every one of them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run from a checkout without installing
OUT = REPO / "bench" / "out"
CONFIG = REPO / "configs" / "scale.yaml"
TRAINVAL_SCENES, TRAINVAL_VAL = 850, 150
CPU_SIDE = ("clips", "kb", "retrieve", "baselines", "evaluate")  # what `dask` recomputes on the cluster


def world_config(n_scenes: int):
    """The rehearsal world at ``n_scenes``: trainval's val share, nuScenes' annotation density."""
    from kept_lib.synthetic import SyntheticWorldConfig

    return SyntheticWorldConfig(n_scenes=n_scenes, n_val_scenes=max(1, round(n_scenes * TRAINVAL_VAL / TRAINVAL_SCENES)),
                                scene_keyframes=40, agent_density=3.6, render_images=True)


def folder_facts(root: Path) -> dict[str, int]:
    """Bytes and files under ``root`` (not following links)."""
    n_bytes = n_files = 0
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            try:
                n_bytes += os.lstat(os.path.join(dirpath, name)).st_size
                n_files += 1
            except FileNotFoundError:
                pass
    return {"bytes": n_bytes, "files": n_files}


def swap_used_kib() -> int:
    fields = dict(line.split(":", 1) for line in Path("/proc/meminfo").read_text().splitlines())
    return int(fields["SwapTotal"].split()[0]) - int(fields["SwapFree"].split()[0])


def machine() -> dict[str, object]:
    return {"host": platform.node(), "platform": platform.platform(), "cpus": os.cpu_count(),
            "python": platform.python_version(), "load_1m": round(os.getloadavg()[0], 2)}


def ensure_world(n_scenes: int, root: Path) -> Path:
    """Write the rehearsal world at ``root/world-N`` once; its facts go to ``world.json`` beside the tables."""
    from kept_lib.synthetic import generate_world

    world = root / f"world-{n_scenes}"
    facts_file = world / "world.json"
    if facts_file.exists():
        return world
    cfg = world_config(n_scenes)
    print(f"[world] writing {n_scenes} scenes to {world} ...", flush=True)
    wall = time.perf_counter()
    generate_world(cfg, world, processes=2)
    wall = time.perf_counter() - wall
    tables = json.loads((world / cfg.version / "sample_annotation.json").read_text())
    samples = json.loads((world / cfg.version / "sample.json").read_text())
    facts = {"scenes": n_scenes, "val_scenes": cfg.n_val_scenes, "samples": len(samples),
             "sample_annotations": len(tables), "boxes_per_sample": round(len(tables) / len(samples), 2),
             "generate_wall_s": round(wall, 1), "generate_processes": 2, "size": folder_facts(world),
             "config": cfg.model_dump(), "machine": machine(),
             "finished": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}
    facts_file.write_text(json.dumps(facts, indent=1))
    print(f"[world] {len(samples)} samples, {facts['boxes_per_sample']} boxes per sample, "
          f"{facts['size']['bytes'] / 2**30:.2f} GiB in {facts['size']['files']} files, {wall:.0f} s", flush=True)
    return world


def _env(store: Path) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "KEPT_ARTIFACTS": str(store), "PYTHONUNBUFFERED": "1"}


def git_commit() -> str:
    return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()


def kept(args: list[str], store: Path, log) -> dict[str, object]:
    """Run ``python -m flows.cli ARGS`` in a new process: wall seconds, its peak RSS (os.wait4), exit code."""
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "flows.cli", *args], cwd=REPO, env=_env(store),
                            stdout=log, stderr=subprocess.STDOUT)
    _pid, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    return {"wall_s": round(wall, 2), "peak_rss_mib": round(usage.ru_maxrss / 1024, 1),
            "rc": os.waitstatus_to_exitcode(status), "user_s": round(usage.ru_utime, 1), "sys_s": round(usage.ru_stime, 1)}


def planned_stages(config_args: list[str], store: Path) -> list[dict[str, object]]:
    out = subprocess.run([sys.executable, "-m", "flows.cli", "plan", "--json", *config_args], cwd=REPO,
                         env=_env(store), capture_output=True, text=True, check=True).stdout
    return json.loads(out)["stages"]


def run_records(store: Path) -> list[dict[str, object]]:
    """The store's run records, oldest first."""
    return [json.loads(r.read_text()) for r in sorted((store / "_runs").glob("*.json"))]


def measure_stage(name: str, config_args: list[str], store: Path, log, *extra: str) -> dict[str, object]:
    """``kept run ... --stage NAME [EXTRA]`` in its own process: the stage's own seconds, status, key and files
    digest from the run record it wrote, beside the process's wall time and peak RSS."""
    proc = kept(["run", *config_args, "--stage", name, *extra], store, log)
    own = next((s for s in run_records(store)[-1]["stages"] if s["stage"] == name), {})
    return {"stage": name, "status": own.get("status"), "stage_s": own.get("seconds"), "key": own.get("key"),
            "files_digest": own.get("files_digest"), **proc, "load_1m": round(os.getloadavg()[0], 2)}


def rehearse(n_scenes: int, world: Path, store: Path) -> Path:
    store.mkdir(parents=True, exist_ok=True)
    config_args = ["-c", str(CONFIG), f"dataset.dataroot={world}"]
    OUT.mkdir(parents=True, exist_ok=True)
    log_path = OUT / f"scale_{n_scenes}.log"
    result: dict[str, object] = {"scenes": n_scenes, "world": json.loads((world / "world.json").read_text()),
                                 "store": str(store), "machine_before": machine(), "swap_kib_before": swap_used_kib(),
                                 "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
                                 "commit": git_commit()}
    stages = planned_stages(config_args, store)
    rows = []
    with open(log_path, "a") as log:
        t_all = time.perf_counter()
        for i, planned in enumerate(stages, 1):
            row = measure_stage(planned["stage"], config_args, store, log)
            rows.append(row)
            print(f"[{i}/{len(stages)}] {row['stage']}: {row['status']} in {row['stage_s']} s "
                  f"(process {row['wall_s']} s, peak RSS {row['peak_rss_mib'] / 1024:.2f} GiB, rc {row['rc']})",
                  flush=True)
            if row["rc"] != 0:
                result["failed"] = row["stage"]
                break
        result["rehearsal_wall_s"] = round(time.perf_counter() - t_all, 1)
        result["stages"] = rows
        if "failed" not in result:
            result["store_ops"] = store_operations(config_args, store, log)
    result["store_size"] = folder_facts(store)
    result["swap_kib_after"] = swap_used_kib()
    result["machine_after"] = machine()
    result["finished"] = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    path = OUT / f"scale_{n_scenes}.json"
    path.write_text(json.dumps(result, indent=1))
    total = sum(r["stage_s"] or 0 for r in rows)
    print(f"[scale {n_scenes}] stages {total:.0f} s, processes {result['rehearsal_wall_s']} s wall, max peak RSS "
          f"{max(r['peak_rss_mib'] for r in rows) / 1024:.2f} GiB, store {result['store_size']['bytes'] / 2**30:.2f} GiB "
          f"in {result['store_size']['files']} files -> {path}", flush=True)
    return path


def store_operations(config_args: list[str], store: Path, log) -> dict[str, object]:
    """Each store operation in a new process, as a user types it."""
    ops: dict[str, object] = {}
    ops["plan"] = kept(["plan", *config_args], store, log)
    cached = [kept(["run", *config_args], store, log) for _ in range(3)]
    ops["cached_rerun"] = {**cached[0], "wall_s": statistics.median(c["wall_s"] for c in cached),
                           "all_wall_s": [c["wall_s"] for c in cached]}
    ops["verify"] = kept(["verify"], store, log)
    ops["lineage"] = kept(["lineage", "-c", str(CONFIG), "evaluate", *config_args[2:]], store, log)
    ops["gc"] = kept(["gc"], store, log)
    for name, op in ops.items():
        print(f"[store] {name}: {op['wall_s']} s, peak RSS {op['peak_rss_mib']:.0f} MiB, rc {op['rc']}", flush=True)
    return ops


def restage(n_scenes: int, world: Path, store: Path, names: list[str]) -> Path:
    """Measure ``names`` again at this checkout's code (their keys moved, so they compute) and replace their
    rows in ``scale_<N>.json``, the replaced ones kept under ``replaced_rows`` with the commit they ran at."""
    path = OUT / f"scale_{n_scenes}.json"
    result = json.loads(path.read_text())
    config_args = ["-c", str(CONFIG), f"dataset.dataroot={world}"]
    commit = git_commit()
    with open(OUT / f"scale_{n_scenes}.log", "a") as log:
        for name in names:
            row = {**measure_stage(name, config_args, store, log), "commit": commit}
            i = next(i for i, r in enumerate(result["stages"]) if r["stage"] == name)
            result.setdefault("replaced_rows", []).append({**result["stages"][i], "commit": result.get("commit")})
            result["stages"][i] = row
            print(f"[restage {n_scenes}] {name}: {row['status']} in {row['stage_s']} s at {commit} "
                  f"(peak RSS {row['peak_rss_mib'] / 1024:.2f} GiB, rc {row['rc']})", flush=True)
    path.write_text(json.dumps(result, indent=1))
    return path


def dask_pass(n_scenes: int, world: Path, store: Path, names: list[str]) -> Path:
    """The CPU-side stages recomputed on a 2-worker LocalCluster; the artifacts compared with the sequential run."""
    sequential = {r["stage"]: r for r in json.loads((OUT / f"scale_{n_scenes}.json").read_text())["stages"]}
    config_args = ["-c", str(CONFIG), f"dataset.dataroot={world}", "run.task_runner=dask", "run.dask_workers=2"]
    commit = git_commit()
    rows = []
    with open(OUT / f"scale_{n_scenes}_dask.log", "a") as log:
        for name in names:
            planned_key = {s["stage"]: s["key"] for s in planned_stages(config_args, store)}[name]
            row = measure_stage(name, config_args, store, log, "--force", name)
            # what the sequential run wrote under the same key: the first record that computed it
            first = next(s for r in run_records(store) for s in r["stages"]
                         if (s["stage"], s["status"], s["key"]) == (name, "computed", row["key"]))
            row.update(sequential_stage_s=sequential[name]["stage_s"], same_key=row["key"] == planned_key,
                       sequential_files_digest=first.get("files_digest"), commit=commit)
            row["same_files"] = row["files_digest"] == row["sequential_files_digest"]
            rows.append(row)
            print(f"[dask] {name}: {row['stage_s']} s (sequential {row['sequential_stage_s']} s), same files: "
                  f"{row['same_files']}, rc {row['rc']}", flush=True)
    path = OUT / f"scale_{n_scenes}_dask.json"
    earlier = json.loads(path.read_text())["stages"] if path.exists() else []  # a pass over fewer stages keeps the rest
    rows = [r for r in earlier if r["stage"] not in names] + rows
    path.write_text(json.dumps({"scenes": n_scenes, "stages": rows, "machine": machine(),
                                "finished": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}, indent=1))
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("step", nargs="?", default="run", choices=["run", "world", "dask", "restage", "curve"])
    parser.add_argument("--scenes", type=int, default=TRAINVAL_SCENES)
    parser.add_argument("--root", type=Path, default=Path("/tmp/kept-scale"), help="worlds and stores go here")
    parser.add_argument("--store", type=Path, default=None, help="the store (default: ROOT/store-N)")
    parser.add_argument("--stages", default="", help="restage: comma-separated stages to measure again")
    parser.add_argument("--only", default=",".join(CPU_SIDE), help="dask: comma-separated stages to recompute")
    args = parser.parse_args()
    args.root.mkdir(parents=True, exist_ok=True)
    world, store = args.root / f"world-{args.scenes}", args.store or args.root / f"store-{args.scenes}"
    if args.step == "world":
        ensure_world(args.scenes, args.root)
    elif args.step == "run":
        rehearse(args.scenes, ensure_world(args.scenes, args.root), store)
    elif args.step == "dask":
        dask_pass(args.scenes, world, store, args.only.split(","))
    elif args.step == "restage":
        restage(args.scenes, world, store, [s for s in args.stages.split(",") if s])
    else:
        from bench.scale_curve import main as curve

        curve()

if __name__ == "__main__":
    main()

"""``run.task_runner=dask``: the same artifacts (keys and content) as the sequential runner.

``kept run --until kb`` on the smoke world on a local 2-worker Dask cluster (DaskTaskRunner), against the
session's sequential smoke run (tests/flows/conftest.py), in separate stores. The task runner is not in any key, so every key must agree; the
clip tables and the kb's files must be equal (its embeddings bit for bit), and the Dask run must really have sharded. The
encoder (not a sharded stage, and most of the time) is the session run's, copied into the Dask store: its
key is the same, so the Dask run reuses it and the kb embeds with the same weights.
(predict's sharded path is checked without Dask in tests/kept_lib/vlm/test_vlm_predict_sharded.py: the
smoke run up to predict trains three LoRA stages, too long for this test.)
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from test_pipeline_smoke import kept, last_run

pytestmark = [pytest.mark.slow, pytest.mark.prefect]

UNTIL_KB = ["dataset", "split", "clips", "encoder", "kb"]


def _manifest(store: Path, stage: str, key: str) -> dict:
    return json.loads((store / stage / key / "manifest.json").read_text())


def test_dask_runner_gives_the_sequential_artifacts(tmp_path, full_store):
    from kept_lib.kb.tables import read_embeddings

    seq, dsk = full_store, tmp_path / "dask"  # the session's sequential smoke run is the reference
    shutil.copytree(seq / "encoder", dsk / "encoder")  # trained once per session, not again here
    kept(dsk, tmp_path / "prefect_dask", "run", "--until", "kb", "run.task_runner=dask", "run.dask_workers=2")
    a = {s: r for s, r in last_run(seq).items() if s in UNTIL_KB}
    b = last_run(dsk)
    assert list(a) == list(b) == UNTIL_KB
    assert {s: r["key"] for s, r in a.items()} == {s: r["key"] for s, r in b.items()}
    assert {s: r["status"] for s, r in b.items()} == {**{s: "computed" for s in UNTIL_KB}, "encoder": "reused"}

    clips_key, kb_key = a["clips"]["key"], a["kb"]["key"]
    assert _manifest(dsk, "clips", clips_key)["summary"]["shards"] > 1
    assert _manifest(seq, "clips", clips_key)["summary"]["shards"] == 1
    assert _manifest(dsk, "kb", kb_key)["summary"]["embed_shards"] > 1
    for f in sorted((seq / "clips" / clips_key).glob("*.parquet")):
        pd.testing.assert_frame_equal(pd.read_parquet(f), pd.read_parquet(dsk / "clips" / clips_key / f.name),
                                      check_exact=True, obj=f.name)
    for f in sorted((seq / "kb" / kb_key / "embeddings").glob("*.parquet")):
        ids_a, emb_a = read_embeddings(f)
        ids_b, emb_b = read_embeddings(dsk / "kb" / kb_key / "embeddings" / f.name)
        assert ids_a == ids_b
        # the same chunks in the same batches on one thread each (kept_lib.kb.embedding): the same floats
        np.testing.assert_array_equal(emb_a, emb_b, err_msg=f.name)
    assert _manifest(dsk, "kb", kb_key)["files_digest"] == _manifest(seq, "kb", kb_key)["files_digest"]


@pytest.fixture
def dask_scheduler(tmp_path):
    """A separately started Dask cluster (``dask scheduler`` + ``dask worker``, as on other machines),
    loopback only; yields its address."""
    import subprocess
    import sys
    import time

    dask_cli = shutil.which("dask", path=str(Path(sys.executable).parent)) or "dask"
    sched_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([dask_cli, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sched_file)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert sched_file.exists(), "dask scheduler did not start"
        procs.append(subprocess.Popen([dask_cli, "worker", "--scheduler-file", str(sched_file), "--nworkers", "2",
                                       "--nthreads", "1", "--no-dashboard", "--host", "127.0.0.1"],
                                      cwd=str(Path(__file__).parents[2]), stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))
        address = json.loads(sched_file.read_text())["address"]
        from distributed import Client

        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=60)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            p.wait(timeout=30)


def _scheduler_task_prefixes(address: str) -> set[str]:
    from distributed import Client

    with Client(address, timeout=30) as client:
        return set(client.run_on_scheduler(lambda dask_scheduler: list(dask_scheduler.task_prefixes)))


def test_remote_cluster_by_address_from_the_cli_and_from_a_deployment_flow(tmp_path, dask_scheduler, full_store):
    """``run.dask_address``: the clips shards run on an existing cluster, both under ``kept run`` (the
    flow's DaskTaskRunner connects to it) and when the flow is started the way a Prefect worker starts a
    deployment (the flow's default task runner: the stage task opens its own client)."""
    import os
    import subprocess
    import sys

    from test_pipeline_smoke import REPO, SMOKE, _env

    seq, cli, deploy = full_store, tmp_path / "cli", tmp_path / "deploy"  # the session's sequential smoke run
    for store in (cli, deploy):  # the world and split are reused, so the runs compute clips, the sharded stage
        for stage in ("dataset", "split"):
            shutil.copytree(seq / stage, store / stage)
    address = f"run.dask_address={dask_scheduler}"
    kept(cli, tmp_path / "ph_cli", "run", "--until", "clips", "run.task_runner=dask", address)
    assert "extract_clips_shard" in _scheduler_task_prefixes(dask_scheduler)

    script = ("import sys; from flows.pipeline import kept_pipeline; "
              "kept_pipeline(config_files=[sys.argv[1]], overrides=sys.argv[2:], until='clips')")
    env = {**_env(deploy, tmp_path / "ph_deploy"), "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
           # the stage task's INFO line is the evidence below; `kept` hides Prefect's INFO lines by default, and an
           # in-process `kept` call earlier in this session may have left that default in os.environ
           "PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL": "INFO"}
    proc = subprocess.run([sys.executable, "-c", script, str(SMOKE), "run.task_runner=dask", address], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "stage shards go to the Dask scheduler at" in proc.stdout + proc.stderr

    key = last_run(seq)["clips"]["key"]
    for store in (cli, deploy):
        assert last_run(store)["clips"]["key"] == key and last_run(store)["clips"]["status"] == "computed"
        assert _manifest(store, "clips", key)["summary"]["shards"] > 1
        for f in sorted((seq / "clips" / key).glob("*.parquet")):
            pd.testing.assert_frame_equal(pd.read_parquet(f), pd.read_parquet(store / "clips" / key / f.name),
                                          check_exact=True, obj=f"{store.name}/{f.name}")

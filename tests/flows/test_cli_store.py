"""Issue 20 through the ``kept`` CLI: one-line user errors with exit 2 (points 7, 8), ``kept verify`` over
folders (2, 5), ``kept gc`` (9) and a read-only store (4). In-process ``main`` where nothing starts Prefect."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from _smoke import read_only_bind_mount_available
from flows.cli import main
from kept_lib.engine import hashcache
from kept_lib.engine.lineage import RunRecord
from kept_lib.engine.dag import plan, run_planned_stage
from kept_lib.engine.store import ArtifactStore

REPO = Path(__file__).parents[2]
ASSETS = REPO / "tests" / "assets"
TOY = ["--pipeline", "toy_kept.graph:TOY"]
FAST = ["source.delay_s=0", "double.delay_s=0", "total.delay_s=0"]


@pytest.fixture
def store_root(tmp_path, monkeypatch) -> Path:
    """An empty store; the env vars main() sets are restored after the test."""
    root = tmp_path / "store"
    monkeypatch.setenv("KEPT_ARTIFACTS", str(root))
    monkeypatch.setenv(hashcache.CACHE_ENV, str(tmp_path / "hashes.sqlite"))
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / "prefect"))
    monkeypatch.chdir(tmp_path)
    return root


def _toy_store(root: Path, *overrides: str) -> dict[str, str]:
    """Build the toy pipeline's enabled stages in ``root`` without Prefect; {stage: key}."""
    from toy_kept.graph import TOY as definition

    store = ArtifactStore(root)
    cfg = definition.load_config([], [*FAST, *overrides])
    keys = {}
    for stage in plan(definition.graph, cfg).stages:
        run_planned_stage(store, stage, cfg, show_progress=False)
        keys[stage.name] = stage.key
    return keys


def _one_kept_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("kept: ") and "Traceback" not in err, err
    return lines[0]


# ------------------------------------------------------------------ points 7 and 8: one line, exit 2


@pytest.mark.parametrize("args, words", [
    (["run", *TOY, "--stage", "nope"], "unknown stage 'nope'"),
    (["run", *TOY, "--force", "nope"], "--force names unknown stage 'nope'"),
    (["run", *TOY, "--until", "flaky"], "--until flaky: the stage is switched off"),
    (["run", *TOY, "--stage", "flaky"], "--stage flaky: the stage is switched off"),
    (["run", *TOY, "--stage", "total", "--upstream", "reuse"], "--upstream reuse: stage total needs source/"),
    (["run", *TOY, "source..n=3"], "empty segment"),
    (["run", *TOY, "source.n=true"], "source.n: expected a number, got true"),
    (["run", *TOY, "double.delay_s=false"], "double.delay_s: expected a number, got false"),
])
def test_user_error_is_one_kept_line_and_exit_2(store_root, capsys, args, words):
    assert main(args) == 2
    assert words in _one_kept_line(capsys)
    assert not store_root.exists()  # refused before anything ran


def test_store_path_that_is_a_file_is_one_line(store_root, capsys, tmp_path):
    (tmp_path / "afile").write_text("")
    for args in (["--store", str(tmp_path / "afile"), "run", *TOY], ["--store", str(tmp_path / "afile"), "verify"],
                 ["--store", str(tmp_path / "afile" / "sub"), "gc", *TOY]):
        assert main(args) == 2
        assert "is not a folder" in _one_kept_line(capsys)


def test_duplicate_yaml_key_is_one_line(store_root, capsys, tmp_path):
    cfg = tmp_path / "dup.yaml"
    cfg.write_text("source:\n  n: 3\ndouble:\n  factor: 2\nsource:\n  n: 4\n")
    assert main(["run", *TOY, "--config", str(cfg)]) == 2
    line = _one_kept_line(capsys)
    assert str(cfg) in line and "'source' is given twice (lines 1 and 5)" in line


def test_unsupported_model_type_fails_before_any_stage(store_root, capsys, tmp_path):
    model = tmp_path / "llama"
    model.mkdir()
    (model / "config.json").write_text(json.dumps({"model_type": "llama"}))
    assert main(["run", "--config", str(ASSETS / "smoke.yaml"), f"vlm.model={model}", f"store.root={store_root}"]) == 2
    line = _one_kept_line(capsys)
    assert "model_type 'llama'" in line and str(model) in line
    assert not store_root.exists()


# ------------------------------------------------------------------ points 2 and 5: verify over folders


def test_verify_names_each_damaged_folder_and_accepts_a_stage(store_root, capsys):
    keys = _toy_store(store_root)
    root = ["--store", str(store_root)]
    assert main([*root, "verify"]) == 0
    assert main([*root, "verify", "double"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert sum(ln.endswith("  ok") for ln in out) == 4 and f"double/{keys['double']}  ok" in out[-1]
    source = store_root / "source" / keys["source"]
    (source / "manifest.json").write_text('["a", "list"]')
    (store_root / "total" / keys["total"] / "manifest.json").write_text(
        (store_root / "double" / keys["double"] / "manifest.json").read_text())  # copied from another artifact
    assert main([*root, "verify"]) == 1
    out = capsys.readouterr().out
    assert f"{source}  DAMAGED: " in out and "list, not an object" in out
    assert f"{store_root / 'total' / keys['total']}  DAMAGED: " in out
    assert main([*root, "verify", "double"]) == 0  # double's own folder is whole (its parent exists)
    # point 5: plan says damaged, show refuses with one line, and a rerun repairs it
    assert main([*root, "plan", *TOY, *FAST]) == 0
    assert "damaged: " in next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("source"))
    assert main([*root, "show", f"source/{keys['source'][:8]}"]) == 2
    assert "no artifact matches" in _one_kept_line(capsys)
    _toy_store(store_root)
    assert main([*root, "verify"]) == 0


# ------------------------------------------------------------------ point 9: gc


def test_gc_lists_then_removes_only_garbage(store_root, capsys):
    current = _toy_store(store_root)
    recorded = _toy_store(store_root, "source.n=4")  # an earlier run's artifacts, named by its run record
    record = RunRecord(store=ArtifactStore(store_root))
    for stage, key in recorded.items():
        record.add(stage, key, "computed", 0.1)
    record.finish()
    old = _toy_store(store_root, "source.n=3")  # no record, not planned: unreferenced
    leftover = store_root / "double" / ".tmp" / f"{current['double']}-0123abcd"
    leftover.mkdir(parents=True)
    (leftover / "half.json").write_text("[1,")
    damaged = store_root / "source" / ".damaged" / f"{current['source']}-1-abcdef"
    damaged.mkdir(parents=True)
    ablation = store_root / "ablation" / ("a" * 32)  # not a pipeline stage: always kept
    ablation.mkdir(parents=True)
    (ablation / "manifest.json").write_text(json.dumps({"stage": "ablation", "key": "a" * 32, "files": {},
                                                        "parents": {"total#0": old["total"]}}))

    args = ["--store", str(store_root), "gc", *TOY, *FAST]
    assert main(args) == 0
    listed = capsys.readouterr().out
    assert listed.count("would remove") == 2, listed
    assert f"{leftover}  (interrupted build" in listed and f"{damaged}  (damaged, moved aside" in listed
    assert all(old[stage] not in listed for stage in old)  # the ablation table needs source.n=3's total & ancestors
    assert leftover.exists() and damaged.exists()  # a dry run removes nothing

    shutil.rmtree(ablation)
    assert main(args) == 0
    listed = capsys.readouterr().out
    for stage in ("source", "double", "total"):
        assert f"{store_root / stage / old[stage]}  (unreferenced artifact" in listed
    assert main([*args, "--yes"]) == 0
    capsys.readouterr()
    for stage in ("source", "double", "total"):
        assert not (store_root / stage / old[stage]).exists()
        assert (store_root / stage / current[stage] / "manifest.json").is_file()
        assert (store_root / stage / recorded[stage] / "manifest.json").is_file()
    assert not leftover.exists() and not damaged.exists()
    assert main(["--store", str(store_root), "verify"]) == 0
    assert main([*args, "--only-plan"]) == 0  # run records no longer protect: the n=4 artifacts are listed
    listed = capsys.readouterr().out
    assert all(f"{store_root / stage / recorded[stage]}  (unreferenced" in listed for stage in recorded)


def test_gc_leaves_a_build_in_progress_alone(store_root, capsys):
    current = _toy_store(store_root)
    store = ArtifactStore(store_root)
    leftover = store_root / "double" / ".tmp" / f"{current['double']}-0123abcd"
    leftover.mkdir(parents=True)
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom kept_lib.engine.key_locks import key_lock\nfrom kept_lib.engine.store import ArtifactStore\n"
         f"with key_lock(ArtifactStore(sys.argv[1]).root, 'double', {current['double']!r}):\n"
         "    print('holding', flush=True); time.sleep(60)", str(store_root)],
        env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "holding"
        assert main(["--store", str(store.root), "gc", *TOY, *FAST]) == 0  # the dry run says so too
        assert f"in use, kept  {leftover}" in capsys.readouterr().out
        assert main(["--store", str(store.root), "gc", *TOY, *FAST, "--yes"]) == 0
        assert f"in use, kept  {leftover}" in capsys.readouterr().out
        assert leftover.exists()
    finally:
        holder.kill()
        holder.wait()


# ------------------------------------------------------------------ point 4: a read-only store


@pytest.mark.slow
@pytest.mark.prefect
def test_read_only_store_serves_a_cached_run_and_refuses_to_compute(tmp_path):
    """Root ignores permission bits, so the store is made read-only by a read-only bind mount of itself in a
    private mount namespace (``unshare -m``) around the ``kept`` process only."""
    if not read_only_bind_mount_available():
        pytest.skip("needs unshare -m and mount (root in a mount namespace) for a read-only bind mount")
    from _smoke import with_prefect_api

    shutil.copytree(ASSETS / "toy_kept", tmp_path / "toy_kept")
    store = tmp_path / "store"
    env = with_prefect_api({**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO)]),
                            "KEPT_ARTIFACTS": str(store), "PREFECT_HOME": str(tmp_path / "prefect-home")})

    def kept(*args: str, read_only: bool = False) -> subprocess.CompletedProcess:
        cmd = [sys.executable, "-m", "flows.cli", "run", *TOY, *FAST, *args]
        if read_only:
            mount = f'mount --bind "{store}" "{store}" && mount -o remount,bind,ro "{store}" && exec "$@"'
            cmd = ["unshare", "-m", "sh", "-c", mount, "sh", *cmd]
        return subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300)

    first = kept()
    assert first.returncode == 0, first.stderr[-3000:]
    runs_before = sorted((store / "_runs").iterdir())
    cached = kept(read_only=True)
    assert cached.returncode == 0, cached.stderr[-3000:]
    assert "Traceback" not in cached.stderr
    assert cached.stderr.count("is not written: the store is not writable") == 1
    assert "source" in cached.stderr and cached.stderr.count("reused") >= 3
    assert sorted((store / "_runs").iterdir()) == runs_before
    must_compute = kept("source.n=2", read_only=True)
    assert must_compute.returncode == 2, must_compute.stderr[-3000:]
    # (Prefect's own log of the failed task run shows its traceback above; the command's verdict is one line)
    kept_lines = [ln for ln in must_compute.stderr.splitlines() if ln.startswith("kept: the artifact store")]
    assert len(kept_lines) == 1 and "is not writable" in kept_lines[0]

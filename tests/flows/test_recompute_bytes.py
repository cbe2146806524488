"""Same key, same bytes (issue 33 point 1): recomputing every stage of the smoke world with ``--force``, in a
new process (its own string-hash seed, its own thread timing), writes every content file byte for byte."""

from __future__ import annotations

import json

import pytest
from _smoke import STAGES, kept, last_run

pytestmark = [pytest.mark.slow, pytest.mark.prefect]


def _content_files(store) -> dict[tuple[str, str], dict[str, str]]:
    """(stage, key) -> {path: sha256} of every file the artifact's manifest lists (the manifest itself is not content)."""
    out = {}
    for manifest in store.glob("*/*/manifest.json"):
        m = json.loads(manifest.read_text())
        out[(m["stage"], m["key"])] = {path: entry["sha256"] for path, entry in m["files"].items()}
    return out


def test_forcing_every_stage_rewrites_the_same_bytes(tmp_path, prefect_home):
    # a store of its own, not a copy of the session's: some files name their store's absolute path (a LoRA
    # adapter's base model, the LLaMA-Factory args' dataroot), which a copy at another path cannot keep
    store = tmp_path / "store"
    kept(store, prefect_home, "run")
    before = _content_files(store)
    # one process forces all stages: each rebuilds on its parents' rebuilt folders, so a difference anywhere
    # would also reach every descendant's inputs
    kept(store, prefect_home, "run", *(arg for stage in STAGES for arg in ("--force", stage)))
    assert {stage: r["status"] for stage, r in last_run(store).items()} == {stage: "forced" for stage in STAGES}
    after = _content_files(store)
    assert after.keys() == before.keys()
    changed = {f"{stage}/{key[:12]}/{path}" for (stage, key), files in after.items()
               for path, sha in files.items() if before[(stage, key)].get(path) != sha}
    assert not changed
    assert all(after[k].keys() == before[k].keys() for k in before)
    assert sum(len(files) for files in after.values()) > 100  # every stage's files, not an empty listing


def test_reproducible_mode_writes_the_same_bytes_whatever_the_outer_environment(tmp_path, prefect_home, monkeypatch):
    # two fresh stores at one path (the LLaMA-Factory args name the dataroot inside it), run one after the other
    # under outer environments that would pick other kernels and thread counts in the native mode
    store, first = tmp_path / "store", tmp_path / "first"
    outer = [{"ATEN_CPU_CAPABILITY": "avx512", "OMP_NUM_THREADS": "2", "MKL_CBWR": "AVX512"},
             {"ATEN_CPU_CAPABILITY": "avx2", "OMP_NUM_THREADS": "1", "OPENBLAS_CORETYPE": "Haswell"}]
    hashes = []
    for env in outer:
        for name, value in env.items():
            monkeypatch.setenv(name, value)
        kept(store, prefect_home, "run", "run.numerics=reproducible")
        hashes.append({f"{stage}/{path}": sha for (stage, _), files in _content_files(store).items()
                       for path, sha in files.items()})
        manifest = json.loads(next(store.glob("encoder/*/manifest.json")).read_text())
        assert manifest["environment"]["numerics"]["torch_cpu_capability"] == "DEFAULT"
        assert manifest["environment"]["numerics"]["torch_threads"] == 1
        store.rename(first if not first.exists() else tmp_path / "second")
    assert hashes[0] == hashes[1] and len(hashes[0]) > 100

"""`kept ablate stages / encoder / retrieval / backbones` end to end on the smoke world.

Each test copies the session's full smoke store (tests/flows/conftest.py), runs one ablation, and checks
per variant exactly which stages recomputed and which were reused (the run records in ``_runs/``), that
the ablation artifact's table has one row of real numbers per variant and protocol (equal to that
variant's evaluate artifact), and that ``kept lineage ablation`` shows every variant's evaluate artifact.
(The top_k ablation is in test_pipeline_smoke.py.)

The ablations run through ``flows.cli.main`` in this process, on one Prefect test server for the module:
a ``kept`` process pays ~20 s of start-up (imports, its own temporary server) and the first model load
of every stage again, which would double these tests' time.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from _smoke import SMOKE, kept

pytestmark = [pytest.mark.slow, pytest.mark.prefect]

PROTOCOLS = ["uniad_noavg", "stp3_temavg"]
METRICS = [f"{m}_{t}" for m in ("L2", "Col") for t in ("1s", "2s", "3s", "avg")]
ALL_STRATEGIES = "kb.ablation_strategies=[exact, kmeans, hnsw, kmeans_hnsw]"  # smoke.yaml builds index/ only
# the Table 5 benchmark at one k, on the smoke world's few queries: about a second per retrieve run
SMALL_BENCH = ["retrieve.bench=true", "retrieve.bench_top_ks=[2]", "retrieve.bench_warmup=5"]


@pytest.fixture(scope="module")
def prefect_server(tmp_path_factory):
    from prefect.testing.utilities import prefect_test_harness

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PREFECT_HOME", str(tmp_path_factory.mktemp("prefect-harness-home")))
        with prefect_test_harness(server_startup_timeout=180):  # a cold start takes 15-22 s on 2 busy cores
            yield


@pytest.fixture
def kept_here(prefect_server, monkeypatch, tmp_path):
    """``kept ARGS`` in this process on ``store``: (exit code, stdout).

    Only stdout is redirected: Prefect's log handlers keep the sys.stderr they were configured with, so
    swapping it per test (capsys) would leave them writing to a closed stream in the next test.
    """
    from flows.cli import main

    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / "prefect-home"))
    saved = dict(os.environ)  # main() sets defaults (KEPT_ARTIFACTS, Prefect's) that must not outlive the test

    def run(store: Path, *args: str) -> tuple[int, str]:
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            rc = main(["--store", str(store), *args])
        assert rc == 0, f"kept {' '.join(args)} exited {rc}:\n{out.getvalue()[-3000:]}"
        return rc, out.getvalue()

    yield run
    os.environ.clear()
    os.environ.update(saved)


def ablate(kept_here, store: Path, name: str, *overrides: str, configs: tuple[Path, ...] = ()
           ) -> tuple[dict, list[dict[str, dict]]]:
    """Run ``kept ablate NAME`` on the smoke config (+ ``configs``); (ablation manifest, per variant
    {stage: run record entry}, in variant order)."""
    from kept_lib.engine.store import ArtifactStore

    before = {p.name for p in (store / "_runs").glob("2*.json")}
    # key=value right after NAME: argparse takes no positionals after an option once NAME is consumed
    options = [a for c in (SMOKE, *configs) for a in ("--config", str(c))]
    _, out = kept_here(store, "ablate", name, *overrides, *options)
    assert "## Ablation: " + name in out
    (manifest,) = [m for m in ArtifactStore(store).iter_manifests() if m["stage"] == "ablation"]
    runs = [json.loads(p.read_text()) for p in (store / "_runs").glob("2*.json") if p.name not in before]
    assert {r["command"] for r in runs} == {"kept-pipeline"} and {r["status"] for r in runs} == {"completed"}
    by_evaluate = {next(s["key"] for s in r["stages"] if s["stage"] == "evaluate"): r for r in runs}
    variants = []  # in the ablation's variant order: its evaluate#i parent is variant i's evaluate artifact
    for i in range(len(manifest["parents"])):
        variants.append({s["stage"]: s for s in by_evaluate[manifest["parents"][f"evaluate#{i}"]]["stages"]})
    assert len(variants) == len(runs) == manifest["summary"]["variants"]
    return manifest, variants


def recomputed(run: dict[str, dict]) -> set[str]:
    return {s for s, r in run.items() if r["status"] != "reused"}


def check_table(kept_here, store: Path, manifest: dict, variants: list[dict[str, dict]], label: str,
                labels: list) -> pd.DataFrame:
    """One row per variant per protocol, labelled in variant order, with the variant's evaluate metrics."""
    table = pd.read_parquet(store / "ablation" / manifest["key"] / "table.parquet")
    assert len(table) == len(variants) * len(PROTOCOLS)
    for protocol in PROTOCOLS:
        rows = table[table.protocol == protocol]
        assert rows[label].tolist() == labels
        for (_, row), run in zip(rows.iterrows(), variants):
            evaluate = json.loads((store / "evaluate" / run["evaluate"]["key"] / "manifest.json").read_text())
            kept_metrics = evaluate["summary"]["metrics"][protocol]["KEPT"]
            assert all(np.isfinite(row[m]) and row[m] == pytest.approx(kept_metrics[m]) for m in METRICS), row
            assert row["L2_avg"] > 0 and row["Avg. Inf. Time (s)"] > 0
    _, tree = kept_here(store, "lineage", "ablation")
    assert tree.splitlines()[0].startswith(f"ablation {manifest['key'][:12]}")
    for run in variants:
        assert f"evaluate {run['evaluate']['key'][:12]}" in tree
    return table


def test_stages_ablation_recomputes_the_lora_chain_from_the_first_switched_off_stage(store_copy, kept_here):
    manifest, runs = ablate(kept_here, store_copy, "stages")
    both, a_off, b_off, none = runs
    assert recomputed(both) == set()  # A + B + C is the smoke run itself
    assert recomputed(a_off) == {"stage_b", "stage_c", "predict", "evaluate"} and "stage_a" not in a_off
    assert recomputed(b_off) == {"stage_c", "predict", "evaluate"} and "stage_b" not in b_off
    assert recomputed(none) == {"stage_c", "predict", "evaluate"} and not {"stage_a", "stage_b"} & set(none)
    assert len({r["stage_c"]["key"] for r in runs}) == 4  # each chain trains its own Stage C
    table = check_table(kept_here, store_copy, manifest, runs, "Stage A", ["✓", "✗", "✓", "✗"])
    assert table[table.protocol == "uniad_noavg"]["Stage B"].tolist() == ["✓", "✓", "✗", "✗"]


def test_encoder_ablation_recomputes_from_the_encoder_down(store_copy, kept_here):
    manifest, runs = ablate(kept_here, store_copy, "encoder")
    below_encoder = {"encoder", "kb", "retrieve", "stage_c", "predict", "baselines", "evaluate"}
    spatial, frequency, full = runs
    assert recomputed(spatial) == recomputed(frequency) == below_encoder
    assert recomputed(full) == set()  # the smoke run's encoder is the full TFSF
    for run in (spatial, frequency):  # the clips and the LoRA stages before Stage C are shared
        assert all(run[s]["key"] == full[s]["key"] for s in ("clips", "backbone", "stage_a", "stage_b"))
    check_table(kept_here, store_copy, manifest, runs, "Encoder", ["spatial_only", "frequency_only", "full"])


def test_retrieval_ablation_reuses_one_kb_artifact(store_copy, kept_here):
    manifest, runs = ablate(kept_here, store_copy, "retrieval", ALL_STRATEGIES, *SMALL_BENCH)
    below_retrieve = {"retrieve", "stage_c", "predict", "baselines", "evaluate"}
    # the first variant builds the kb with every strategy (smoke.yaml builds one); the others reuse it
    assert recomputed(runs[0]) == {"kb"} | below_retrieve
    assert all(recomputed(r) == below_retrieve for r in runs[1:])
    assert len({r["kb"]["key"] for r in runs}) == 1 and len({r["retrieve"]["key"] for r in runs}) == 4
    assert all(r["encoder"]["status"] == "reused" for r in runs)  # nothing is re-embedded by a new encoder
    strategies = ["exact", "kmeans", "hnsw", "kmeans_hnsw"]
    for run, strategy in zip(runs, strategies):
        summary = json.loads((store_copy / "retrieve" / run["retrieve"]["key"] / "manifest.json").read_text())["summary"]
        assert summary["strategy"] == strategy
    table = check_table(kept_here, store_copy, manifest, runs, "Retrieval", strategies)
    assert (table["Retrieval p50 (µs)"] > 0).all() and table["Recall@k"].between(0, 1).all()
    assert (table[table.Retrieval == "exact"]["Recall@k"] == 1.0).all()


def _tiny_backbone(path: Path, seed: int, layers: int) -> Path:
    """A local Qwen2-VL checkpoint folder (save_pretrained), as a user's downloaded weights would be."""
    from kept_lib.vlm.config import VLMConfig
    from kept_lib.vlm.tiny_vlm import build_tiny_vlm

    return build_tiny_vlm(path, VLMConfig(seed=seed, tiny_num_layers=layers))


def test_backbones_ablation_from_the_config_list(store_copy, kept_here, tmp_path):
    small = _tiny_backbone(tmp_path / "models" / "tiny-1layer", seed=1, layers=1)
    other = _tiny_backbone(tmp_path / "models" / "tiny-2layer", seed=2, layers=2)
    cfg = tmp_path / "backbones.yaml"
    cfg.write_text(f"ablations:\n  backbones: [{json.dumps(str(small))}, {json.dumps(str(other))}]\n")
    # one torch thread, as the built-in tiny backbone gets (a local folder gets torch's default otherwise)
    manifest, runs = ablate(kept_here, store_copy, "backbones", "vlm.cpu_threads=1", configs=(cfg,))
    vlm_chain = {"backbone", "stage_a", "stage_b", "stage_c", "predict", "evaluate"}
    assert [recomputed(r) for r in runs] == [vlm_chain, vlm_chain]
    assert all(r[s]["status"] == "reused" for r in runs for s in ("encoder", "kb", "retrieve", "baselines"))
    for run, path, layers in zip(runs, (small, other), (1, 2)):
        summary = json.loads((store_copy / "backbone" / run["backbone"]["key"] / "manifest.json").read_text())["summary"]
        assert (summary["source"], summary["path"], summary["num_layers"]) == ("local", str(path.resolve()), layers)
    check_table(kept_here, store_copy, manifest, runs, "Backbone", ["tiny-1layer", "tiny-2layer"])


def test_ablate_checks_every_variant_before_running_anything(tmp_path):
    store, home = tmp_path / "store", tmp_path / "ph"
    nowhere = f"ablations.backbones=[{tmp_path}/nowhere]"
    proc = kept(store, home, "ablate", "backbones", nowhere, "--config", str(SMOKE), check=False)
    assert proc.returncode == 2 and f"{tmp_path}/nowhere does not exist" in proc.stderr
    # --backbone replaces the config's list
    proc = kept(store, home, "ablate", "backbones", nowhere, "--config", str(SMOKE), "--backbone", f"{tmp_path}/else",
                check=False)
    assert proc.returncode == 2 and f"{tmp_path}/else does not exist" in proc.stderr and "nowhere" not in proc.stderr
    proc = kept(store, home, "ablate", "retrieval", "--config", str(SMOKE), check=False)
    assert proc.returncode == 2 and "kb.ablation_strategies" in proc.stderr
    assert not store.exists() or not any((store / "_runs").glob("*.json"))  # nothing ran

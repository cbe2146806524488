"""`kept show / lineage / plan / artifacts / config / results`, in process, on a store laid out at the smoke
config's planned keys: what the user's config plans is shown (never the last run's variant), outputs name the
config they came from, tables have headers, and bad input is one `kept: ...` line with exit code 2.

The store's artifacts are small hand-written folders at the real planned keys (the commands read manifests
and a few files, they do not rerun stages); one test at the end runs `kept results` on a real smoke run.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
from pathlib import Path

import pytest
import yaml
from _smoke import SMOKE

from flows.cli import main
from kept_lib import KEPT_PIPELINE
from kept_lib.engine.lineage import RunRecord, artifact_config_digest, config_digest
from kept_lib.engine.dag import load_definition, plan
from kept_lib.results import BEGIN, END, read_block, seed_overrides
from kept_lib.engine.store import ArtifactStore

VARIANT = "evaluate.n_report_clips=2"  # an override that changes only the evaluate key


def _metrics(l2: float) -> dict:
    cols = {"L2_1s": l2 / 2, "L2_2s": l2, "L2_3s": 1.5 * l2, "L2_avg": l2, "Col_1s": 0.0, "Col_2s": 1.0, "Col_3s": 2.0,
            "Col_avg": 1.0, "n_samples": 6}
    return {"uniad_noavg": {"KEPT": cols, "constant_velocity": {**cols, "L2_avg": l2 / 3}}}


def _put(store: ArtifactStore, planned, label: str = "", l2: float = 5.0) -> None:
    """A small artifact at ``planned``'s key with its real manifest fields (evaluate: table.md + metrics)."""

    def build(out, ckpt):
        if planned.name == "evaluate":
            (out / "table.md").write_text(f"# Evaluation {label}\n\n| uniad_noavg | KEPT | {l2:.2f} |\n")
            (out / "report.html").write_text("<html></html>")
            return {"metrics": _metrics(l2), "subset": "test", "n_evaluated": 6, "n_failed": 0,
                    "failure_policy": "stay_still"}
        (out / "x.txt").write_text(planned.name)
        return {}

    fields = {"parents": planned.parents, "config": planned.config, "code_version": planned.code_version,
              "code_modules": planned.code_modules, "entry": planned.entry}
    store.compute(planned.name, planned.key, build, fields)


@pytest.fixture(scope="module")
def layout(tmp_path_factory):
    """The smoke plan stored whole, then a variant run (VARIANT) that is the store's latest run."""
    root = tmp_path_factory.mktemp("inspect-store")
    definition = load_definition(KEPT_PIPELINE)
    cfg = definition.load_config([str(SMOKE)], [])
    main_plan = plan(definition.graph, cfg)
    variant_cfg = definition.load_config([str(SMOKE)], [VARIANT])
    variant_plan = plan(definition.graph, variant_cfg)
    store = ArtifactStore(root)
    for s in main_plan.stages:
        _put(store, s, "main", 5.0)
    _put(store, variant_plan.get("evaluate"), "variant", 7.0)
    seed_plan = plan(definition.graph, definition.load_config([str(SMOKE)], seed_overrides(1)), until="evaluate")
    _put(store, seed_plan.get("evaluate"), "seed 1", 6.0)  # only what `kept results --seeds 1` reads
    for p, c in ((main_plan, cfg), (variant_plan, variant_cfg)):
        run = RunRecord(store=store, command="kept-pipeline", config_digest=config_digest(c.model_dump(mode="json")))
        for s in p.stages:
            run.add(s.name, s.key, "computed" if p is main_plan or s.name == "evaluate" else "reused", 0.1)
        run.finish()
    assert main_plan.get("evaluate").key != variant_plan.get("evaluate").key
    return {"root": root, "main": main_plan, "variant": variant_plan, "seed_1": seed_plan, "digest": config_digest(cfg.model_dump(mode="json")),
            "variant_digest": config_digest(variant_cfg.model_dump(mode="json"))}


@pytest.fixture
def kept_cli(monkeypatch, tmp_path):
    """``kept ARGS`` in this process: (exit code, stdout, stderr); the environment main() sets is undone."""
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / "prefect-home"))
    monkeypatch.delenv("KEPT_ARTIFACTS", raising=False)
    saved = dict(os.environ)

    def run(*args: str) -> tuple[int, str, str]:
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main(list(args))
            except SystemExit as e:  # argparse: --version, usage errors
                rc = e.code
        return rc, out.getvalue(), err.getvalue()

    yield run
    os.environ.clear()
    os.environ.update(saved)


def test_show_evaluate_is_the_planned_artifact_with_its_table_and_provenance(layout, kept_cli):
    key = layout["main"].get("evaluate").key
    rc, out, err = kept_cli("show", "evaluate", "--config", str(SMOKE), "--store", str(layout["root"]))
    assert rc == 0, err
    first = out.splitlines()[0]
    assert first.startswith(f"evaluate/{key}: planned by config digest {layout['digest']}") and "overrides none" in first
    assert "Evaluation main" in out and "Evaluation variant" not in out  # not the latest run's variant
    # these hand-made artifacts have no provenance.json: show derives it from the manifests
    assert "dataset    synthetic nuScenes-format world" in out and "tiny Qwen2-VL from random weights" in out
    assert "NOTE       Demo model" in out  # the demo-backbone banner
    assert f"report     {layout['root'] / 'evaluate' / key / 'report.html'}" in out
    assert '"metrics"' not in out  # the table, not the raw manifest


def test_show_follows_overrides_and_names_them(layout, kept_cli):
    key = layout["variant"].get("evaluate").key
    rc, out, _ = kept_cli("--store", str(layout["root"]), "show", "evaluate", "-c", str(SMOKE), VARIANT)
    assert rc == 0
    assert out.startswith(f"evaluate/{key}: planned by config digest {layout['variant_digest']}")
    assert f"overrides {VARIANT}" in out.splitlines()[0] and "Evaluation variant" in out


def test_show_json_prints_the_manifest(layout, kept_cli):
    rc, out, _ = kept_cli("show", "evaluate", "--json", "-c", str(SMOKE), "--store", str(layout["root"]))
    manifest = json.loads(out)
    assert rc == 0 and manifest["key"] == layout["main"].get("evaluate").key and manifest["summary"]["metrics"]


def test_a_planned_artifact_missing_from_the_store_is_one_line(layout, kept_cli):
    rc, out, err = kept_cli("show", "evaluate", "-c", str(SMOKE), "predict.limit=5", "--store", str(layout["root"]))
    assert rc == 2 and out == ""
    assert err.startswith("kept: evaluate/") and "is not in the store" in err and "kept run --until evaluate" in err
    assert len(err.strip().splitlines()) == 1


def test_lineage_is_the_planned_tree_with_a_labelled_status(layout, kept_cli):
    main_plan = layout["main"]
    rc, out, _ = kept_cli("lineage", "evaluate", "-c", str(SMOKE), "--store", str(layout["root"]))
    assert rc == 0
    lines = out.splitlines()
    assert lines[0].startswith(f"evaluate {main_plan.get('evaluate').key[:12]}")
    assert "not in last run" in lines[0]  # the latest run computed the variant, not this one
    dataset = next(line for line in lines if f"dataset {main_plan.get('dataset').key[:12]}" in line)
    assert dataset.endswith("last run: reused")
    assert f"planned by config digest {layout['digest']}" in out and "columns: stage, key" in out


@pytest.mark.parametrize("argv, message", [
    (["lineage", "evaluat"], "unknown stage 'evaluat'"),
    (["show", "nope"], "unknown stage 'nope'"),
    (["run", "retrieve.topk=3"], "did you mean 'retrieve.top_k'?"),
    (["config", "retreive.top_k=3"], "did you mean 'retrieve'?"),
])
def test_bad_input_is_one_line_and_exit_2(layout, kept_cli, argv, message):
    rc, _, err = kept_cli(*argv[:1], "--store", str(layout["root"]), "-c", str(SMOKE), *argv[1:])
    assert rc == 2 and message in err and "Traceback" not in err, err


def test_plan_and_artifacts_have_headers_and_explain_the_status(layout, kept_cli):
    rc, out, _ = kept_cli("plan", "-c", str(SMOKE), "--store", str(layout["root"]))
    lines = out.splitlines()
    assert rc == 0 and lines[0].split() == ["stage", "key", "code", "in", "store", "parents"]
    assert lines[1].split()[:2] == ["dataset", layout["main"].get("dataset").key[:12]]
    assert all("stored" in line for line in lines[1:14]) and "'to compute' = it does not" in out
    assert f"config digest {layout['digest']}" in out
    rc, out, _ = kept_cli("artifacts", "--store", str(layout["root"]))
    lines = out.splitlines()
    assert rc == 0 and lines[0].split() == ["stage", "key", "created", "size", "compute", "time", "last", "run"]
    evaluates = [line for line in lines if line.startswith("evaluate ")]
    assert sorted(line.split()[-1] for line in evaluates) == ["-", "-", "computed"]  # main, seed 1; the variant ran last
    assert "what the latest `kept run` did with the artifact: computed | reused" in out


def test_config_digest_lookup_finds_runs_and_artifacts(layout, kept_cli):
    rc, out, _ = kept_cli("config", "--digest", layout["variant_digest"][:7], "--store", str(layout["root"]))
    assert rc == 0 and "runs with config digest" in out and layout["variant_digest"] in out
    ev = ArtifactStore(layout["root"]).read_manifest("evaluate", layout["variant"].get("evaluate").key)
    rc, out, _ = kept_cli("config", "--digest", artifact_config_digest(ev), "--store", str(layout["root"]))
    assert rc == 0 and f"evaluate  {ev['key'][:12]}" in out and '"n_report_clips": 2' in out
    rc, _, err = kept_cli("config", "--digest", "ffffffffffff", "--store", str(layout["root"]))
    assert rc == 2 and err.startswith("kept: no run or artifact")


def test_config_prints_the_effective_store_root_and_stays_a_valid_config(kept_cli, monkeypatch, tmp_path):
    monkeypatch.setenv("KEPT_ARTIFACTS", str(tmp_path / "elsewhere"))
    rc, out, _ = kept_cli("config", "-c", str(SMOKE))
    assert rc == 0
    root_line = next(line for line in out.splitlines() if line.startswith("  root:"))
    assert root_line == f"  root: null  # effective root: {tmp_path / 'elsewhere'} (from $KEPT_ARTIFACTS)"
    definition = load_definition(KEPT_PIPELINE)
    assert yaml.safe_load(out) == definition.load_config([str(SMOKE)], []).model_dump(mode="json")


def test_version_and_store_after_the_subcommand(layout, kept_cli):
    rc, out, _ = kept_cli("--version")
    assert rc == 0 and out.startswith("kept ")
    rc, before, _ = kept_cli("--store", str(layout["root"]), "artifacts")
    rc2, after, _ = kept_cli("artifacts", "--store", str(layout["root"]))
    assert rc == rc2 == 0 and before == after and str(layout["root"]) in after


def test_render_scene_of_an_unknown_scene_or_dataroot_is_one_line(kept_cli, tmp_path):
    sys.path.insert(0, str(Path(__file__).parents[1] / "kept_lib" / "clips"))
    from nuscenes_fixture import VERSION, build_fixture

    root = build_fixture(tmp_path / "nusc", write_images=False)
    rc, _, err = kept_cli("render-scene", "scene-9999", "--dataroot", str(root), "--version", VERSION,
                          "--out", str(tmp_path / "x.png"))
    assert rc == 2 and err.startswith("kept: render-scene: scene 'scene-9999' is not in") and len(err.splitlines()) == 1
    rc, _, err = kept_cli("render-scene", "scene-line", "--dataroot", str(tmp_path / "none"), "--version", VERSION)
    assert rc == 2 and err.strip() == f"kept: nuScenes dataroot {tmp_path / 'none'} does not exist"


def test_nuscenes_precheck_names_every_missing_table_at_once(kept_cli, tmp_path):
    sys.path.insert(0, str(Path(__file__).parents[1] / "kept_lib" / "clips"))
    from nuscenes_fixture import VERSION, build_fixture

    root = build_fixture(tmp_path / "nusc", write_images=False)
    for table in ("scene", "sample", "ego_pose"):
        (root / VERSION / f"{table}.json").unlink()
    rc, _, err = kept_cli("run", "--store", str(tmp_path / "store"), "dataset.source=nuscenes",
                          f"dataset.dataroot={root}", f"dataset.version={VERSION}", "--until", "dataset")
    assert rc == 2 and "3 table file(s) missing" in err and "ego_pose.json, sample.json, scene.json" in err, err
    assert not (tmp_path / "store").exists()


def test_results_quote_the_planned_run_and_its_spread(layout, kept_cli, tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\n{BEGIN}\nold figures\n{END}\n\nafter\n")
    out = tmp_path / "results.json"
    rc, _, err = kept_cli("results", "-c", str(SMOKE), "--store", str(layout["root"]), "--out", str(out),
                          "--readme", str(readme))
    assert rc == 0, err
    results = json.loads(out.read_text())
    assert results["run"]["key"] == layout["main"].get("evaluate").key
    assert results["run"]["config_digest"] == layout["digest"] and results["run"]["overrides"] == []
    assert results["machine"]["cpu_count"] == str(os.cpu_count()) and results["machine"]["platform"]
    assert results["provenance"]["demo_backbone"] is True
    assert results["spread"]["n_runs"] == 1 and "no run-to-run spread" in results["spread"]["note"]
    block = read_block(readme.read_text())
    assert "old figures" not in block and "| KEPT | 2.50 | 5.00 | 7.50 | 5.00 | 1.00 | – |" in block
    assert readme.read_text().endswith("after\n")
    rc, _, err = kept_cli("results", "-c", str(SMOKE), "--store", str(layout["root"]), "--out", str(out),
                          "--spread-run", VARIANT)
    assert rc == 0, err
    spread = json.loads(out.read_text())["spread"]
    assert spread["n_runs"] == 2 and spread["runs"][1]["key"] == layout["variant"].get("evaluate").key
    kept_l2 = spread["metrics"]["uniad_noavg"]["KEPT"]["L2_avg"]
    assert (kept_l2["min"], kept_l2["max"], kept_l2["n"]) == (5.0, 7.0, 2) and kept_l2["std"] == pytest.approx(2 ** 0.5)
    rc, printed, _ = kept_cli("results", "--from", str(out))
    assert rc == 0 and "| KEPT | 2.50 | 5.00 | 7.50 | 5.00 | 1.00 | 5.00–7.00 |" in printed
    rc, _, err = kept_cli("results", "-c", str(SMOKE), "--store", str(layout["root"]), "--out", str(out), "--seeds", "1")
    spread = json.loads(out.read_text())["spread"]
    assert rc == 0 and [r["key"] for r in spread["runs"]] == [layout["main"].get("evaluate").key,
                                                             layout["seed_1"].get("evaluate").key], err
    assert spread["metrics"]["uniad_noavg"]["KEPT"]["L2_avg"]["max"] == 6.0 and "stage_c.seed=1" in spread["runs"][1]["how"]
    rc, _, err = kept_cli("results", "-c", str(SMOKE), "--store", str(layout["root"]), "--out", str(out), "--seeds", "2")
    assert rc == 2 and "is not in the store" in err and "stage_c.seed=2" in err  # names the run to do
    rc, _, err = kept_cli("results", "-c", str(SMOKE), "--store", str(layout["root"]), "--out", str(out), "--seeds", "x")
    assert rc == 2 and err.startswith("kept: --seeds takes comma-separated integers")


def test_results_compare_writes_one_named_block_from_results_files_and_refuses_bad_uses(layout, kept_cli, tmp_path):
    main_file, variant_file = tmp_path / "main.json", tmp_path / "variant.json"
    for out, extra in ((main_file, []), (variant_file, VARIANT.split())):
        rc, _, err = kept_cli("results", "-c", str(SMOKE), "--store", str(layout["root"]), *extra, "--out", str(out))
        assert rc == 0, err
    readme = tmp_path / "README.md"
    readme.write_text(f"{BEGIN}\nmain\n{END}\n<!-- results:cmp:begin -->\nold\n<!-- results:cmp:end -->\n")
    rc, _, err = kept_cli("results", "--compare", str(main_file), str(variant_file), "--readme", str(readme),
                          "--block", "cmp")
    assert rc == 0, err
    block = read_block(readme.read_text(), "cmp")
    assert "old" not in block and read_block(readme.read_text()) == f"{BEGIN}\nmain\n{END}"
    assert f"`{main_file}`, `{variant_file}`" in block and f"({VARIANT})" in block
    assert "| 1 | 2.50 | 5.00 | 7.50 | 5.00 |" in block and "| 2 |" in block  # KEPT of the main run, both runs' rows
    for args, says in ((["--compare", str(main_file), "--readme", str(readme)], "needs --block NAME"),
                       (["--compare", str(main_file), "--out", str(tmp_path / "x.json")], "neither --out nor --from"),
                       (["--compare", str(main_file), str(tmp_path / "absent.json")], "does not exist"),
                       (["--compare", str(main_file)], "at least two")):
        rc, out, err = kept_cli("results", *args)
        assert rc == 2 and err.startswith("kept: ") and says in err and len(err.strip().splitlines()) == 1, (args, err)


@pytest.mark.slow
@pytest.mark.prefect
def test_results_of_a_real_smoke_run_equal_its_evaluate_table(full_store, kept_cli, tmp_path):
    import pandas as pd

    out = tmp_path / "results.json"
    rc, _, err = kept_cli("results", "-c", str(SMOKE), "--store", str(full_store), "--out", str(out))
    assert rc == 0, err
    results = json.loads(out.read_text())
    runs = [json.loads(p.read_text()) for p in sorted((full_store / "_runs").glob("2*.json"))]
    first = runs[0]  # the smoke run that built the store computed every stage
    evaluate = next(s for s in first["stages"] if s["stage"] == "evaluate")
    assert evaluate["status"] == "computed"
    assert results["run"]["key"] == evaluate["key"] and results["run"]["computed_by_run"]["run_id"] == first["run_id"]
    table = pd.read_parquet(full_store / "evaluate" / evaluate["key"] / "table.parquet")
    for row in table.itertuples():
        assert results["metrics"][row.protocol][row.method]["L2_avg"] == pytest.approx(row.L2_avg)

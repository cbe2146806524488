"""The CLI's small inconsistencies (issue 37 point 7): stage-name hints, contradictory flags refused, a new
store named, ``--json`` wherever a table is printed, and `kept results` hints that fit where it wrote."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from _inprocess import ASSETS, NO_DELAY, TOY, build_toy_store, isolate_env, kept_main

from flows.cli import parse_cli
from flows.commands.results import _screenshot_hint

REPO = Path(__file__).parents[2]


@pytest.fixture
def toy(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ASSETS))
    store = tmp_path / "store"
    keys = build_toy_store(store)
    isolate_env(monkeypatch, store, tmp_path / "prefect-home")
    monkeypatch.chdir(tmp_path)
    return store, keys


def _one_error(rc: int, err: str) -> str:
    assert rc == 2, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("kept: ") and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("flag,typo,meant", [("--stage", "doubel", "double"), ("--until", "totl", "total"),
                                             ("--force", "sourse", "source")])
def test_a_misspelt_stage_gets_a_did_you_mean(toy, capfd, flag, typo, meant):
    line = _one_error(*kept_main(capfd, "run", "--pipeline", TOY, flag, typo, *NO_DELAY)[::2])
    assert f"unknown stage {typo!r} (did you mean {meant!r}?)" in line


def test_a_stage_name_nothing_like_any_gets_no_guess(toy, capfd):
    line = _one_error(*kept_main(capfd, "run", "--pipeline", TOY, "--stage", "zzzzzz", *NO_DELAY)[::2])
    assert "did you mean" not in line and "stages: source, double, total" in line


def test_stage_and_until_together_are_refused_before_anything_runs(toy, capfd):
    store, _ = toy
    line = _one_error(*kept_main(capfd, "run", "--pipeline", TOY, "--stage", "total", "--until", "double", *NO_DELAY)[::2])
    assert "--stage total and --until double contradict" in line
    assert not (store / "_runs").exists()


@pytest.mark.parametrize("argv", [["--store", "a", "show", "x", "--store", "b"], ["--store", "a", "--store", "b", "plan"],
                                  ["plan", "--store", "a", "--store", "a"]])
def test_two_store_flags_are_refused(argv, capsys):
    with pytest.raises(SystemExit) as e:
        parse_cli(argv)
    assert e.value.code == 2 and "--store is given 2 times" in capsys.readouterr().err


def test_plan_in_a_folder_without_a_store_says_it_is_new_and_where(toy, capfd, monkeypatch, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    monkeypatch.delenv("KEPT_ARTIFACTS")  # the default: ./artifacts of the working directory
    rc, out, err = kept_main(capfd, "plan", "--pipeline", TOY, *NO_DELAY)
    assert rc == 0
    assert f"the store {elsewhere / 'artifacts'} does not exist yet" in err and "default ./artifacts" in err
    rc, out, _ = kept_main(capfd, "plan", "--pipeline", TOY, "--json", *NO_DELAY)
    assert json.loads(out)["store_is_new"] is True
    assert not (elsewhere / "artifacts").exists()  # planning creates nothing


def test_plan_of_an_existing_store_says_nothing_about_a_new_one(toy, capfd):
    store, keys = toy
    rc, out, err = kept_main(capfd, "plan", "--pipeline", TOY, *NO_DELAY)
    assert rc == 0 and "does not exist yet" not in err and "holds no artifact" not in err
    plan = json.loads(kept_main(capfd, "plan", "--pipeline", TOY, "--json", *NO_DELAY)[1])
    assert plan["store_is_new"] is False and plan["store"] == str(store)
    assert {s["stage"]: (s["key"], s["state"]) for s in plan["stages"]} == {k: (v, "stored") for k, v in keys.items()}
    assert plan["switched_off"] == ["flaky"] and plan["overrides"] == list(NO_DELAY)
    for s in plan["stages"]:  # the text table shows the same keys and states
        assert any(line.split()[:2] == [s["stage"], s["key"][:12]] and "stored" in line for line in out.splitlines())


def test_artifacts_verify_and_lineage_take_json(toy, capfd):
    store, keys = toy
    listed = json.loads(kept_main(capfd, "artifacts", "--json")[1])
    assert {(a["stage"], a["key"]) for a in listed["artifacts"]} == set(keys.items())
    assert all(a["bytes"] == sum(f["size"] for f in json.loads((store / a["stage"] / a["key"] / "manifest.json")
                                                                 .read_text())["files"].values()) for a in listed["artifacts"])
    (store / "double" / keys["double"] / "values.json").write_text("[]")  # damage one
    rc, out, _ = kept_main(capfd, "verify", "--json")
    verdict = json.loads(out)
    assert rc == 1 and (verdict["checked"], verdict["damaged"]) == (3, 1)
    assert {(f["stage"], f["ok"]) for f in verdict["folders"]} == {("source", True), ("double", False), ("total", True)}
    lineage = json.loads(kept_main(capfd, "lineage", "total", "--pipeline", TOY, "--json", *NO_DELAY)[1])
    assert lineage["artifact"] == f"total/{keys['total']}"
    nodes = {n["stage"]: n for n in lineage["nodes"]}
    assert [n["stage"] for n in lineage["nodes"]] == ["total", "double", "source"]  # child before its parents
    assert nodes["total"]["parents"] == {"double": keys["double"]} and nodes["double"]["parents"] == {"source": keys["source"]}
    assert nodes["source"]["parents"] == {} and not any(n["missing"] for n in nodes.values())


def test_results_outside_docs_gets_no_command_that_overwrites_the_docs_picture(tmp_path):
    report = tmp_path / "store" / "evaluate" / "abc" / "report.html"
    mine = _screenshot_hint(tmp_path / "mine" / "results.json", report)
    assert "docs/images/report.png" not in mine and str(tmp_path / "mine" / "report.png") in mine
    docs = _screenshot_hint(REPO / "docs" / "results.json", report)
    assert str(REPO / "docs" / "images" / "report.png") in docs


def test_a_results_block_names_the_file_it_comes_from():
    from kept_lib.results import read_results, render_block

    results = read_results(REPO / "docs" / "results.json")
    assert "from `/tmp/x/mine.json`:" in render_block(results, source="/tmp/x/mine.json")
    assert "docs/results.json" not in render_block(results, source="/tmp/x/mine.json")


def test_a_copied_toy_store_runs_verifies_and_shows_from_the_copy(toy, capfd, monkeypatch, tmp_path):
    import shutil

    store, keys = toy
    copy = tmp_path / "moved" / "store"
    shutil.copytree(store, copy)
    shutil.rmtree(store)  # the folder it was made in is gone
    monkeypatch.setenv("KEPT_ARTIFACTS", str(copy))
    rc, out, err = kept_main(capfd, "run", "--pipeline", TOY, *NO_DELAY)  # fully cached: no Prefect
    assert rc == 0 and out.strip() == str(copy / "total" / keys["total"]), err
    rc, out, err = kept_main(capfd, "verify")
    assert rc == 0 and out.count(" ok") == 3 and str(store) not in out, out + err
    rc, out, _ = kept_main(capfd, "show", "total", "--pipeline", TOY, *NO_DELAY)
    assert rc == 0 and f"path       {copy / 'total' / keys['total']}" in out and str(store) + "/" not in out

"""Hostile inputs through the command line: each ends in one `kept: ...` line and exit 2, with nothing
printed before it (issue 36, points 5 and 6). In this process (nothing is killed or run concurrently)."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import pytest
from _inprocess import NO_DELAY, TOY, build_toy_store, isolate_env, kept_main

REPO = Path(__file__).parents[2]
sys.path.insert(0, str(REPO / "tests" / "kept_lib"))
from test_hostile_config import billion_laughs  # noqa: E402


def _one_kept_line(rc: int, out: str, err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, (rc, err[-3000:])
    assert len(lines) == 1 and lines[0].startswith("kept: ") and not out.strip(), (out[-2000:], err[-3000:])
    assert len(lines[0]) < 1_000, lines[0][:2000]
    return lines[0]


@pytest.fixture
def env(tmp_path, monkeypatch):
    isolate_env(monkeypatch, tmp_path / "store", tmp_path / "prefect")
    return tmp_path


@pytest.mark.parametrize("document, named", [
    ("bomb:\n" + billion_laughs(), "expands to more than 100,000 values through its aliases"),
    ("encoder:\n  epochs:\n" + billion_laughs(indent="    "), "expands to more than 100,000 values"),
    (b"encoder:\n  epochs: 3 # caf\xe9\n", "is not UTF-8 text"),
    ("encoder: " + "[" * 100_000 + "]" * 100_000 + "\n", "nests deeper than 64 levels"),
])
@pytest.mark.parametrize("command", ["plan", "run"])
def test_a_hostile_config_is_one_line_exit_2(env, capfd, document, named, command):
    path = env / "hostile.yaml"
    path.write_bytes(document if isinstance(document, bytes) else document.encode())
    t0 = time.monotonic()
    line = _one_kept_line(*kept_main(capfd, command, "--config", str(path)))
    assert time.monotonic() - t0 < 30 and str(path) in line and named in line, line
    assert not (env / "store").exists()  # refused before anything ran


def _deep_json(depth: int) -> str:
    return '{"tok": ' + "[" * depth + "]" * depth + "}"


@pytest.mark.parametrize("content, named", [
    (_deep_json(100_000), "nests too deep"),
    ('{"tok": [[' + "9" * 5_000 + ", 1]]}", None),  # read as a float: a non-finite entry, not a parser crash
    ("[" + "1," * 10 + "1]", "expected a JSON object"),
    (b'{"tok": "caf\xe9"}', "not a JSON file"),
])
def test_kept_score_on_a_hostile_file_is_one_line_exit_2(env, capfd, content, named):
    path = env / "scores.json"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    rc, out, err = kept_main(capfd, "score", str(path))
    assert "Traceback" not in err
    if named is None:  # it parses (the huge integer as inf); with no store to score against, one line still
        _one_kept_line(rc, out, err)
        from kept_lib.evaluation.export import check_entry, read_prediction_file

        assert check_entry(read_prediction_file(path)["tok"] * 6, 1e4) == (None, "not_finite")
        return
    assert named in _one_kept_line(rc, out, err)


def test_kept_score_refuses_a_file_over_the_size_limit_before_reading_it(env, capfd, monkeypatch):
    from kept_lib.evaluation import export

    path = env / "huge.json"
    with open(path, "wb") as f:  # sparse: 200 MB on paper, no disk used
        f.truncate(200 * 2**20)
    opened = []
    real_open = open
    monkeypatch.setattr("builtins.open", lambda p, *a, **kw: (opened.append(str(p)), real_open(p, *a, **kw))[1])
    line = _one_kept_line(*kept_main(capfd, "score", str(path)))
    monkeypatch.undo()
    assert f"{path}: 200 MiB is larger than the {export.MAX_PREDICTION_FILE_BYTES // 2**20} MiB" in line
    assert str(path) not in opened  # refused on its size, never read


def test_export_predictions_of_an_artifact_that_is_not_evaluate_is_one_line_exit_2(env, capfd):
    keys = build_toy_store(env / "store")
    line = _one_kept_line(*kept_main(capfd, "export-predictions", f"source/{keys['source']}", "--pipeline", TOY,
                                     *NO_DELAY, "--out", str(env / "x.json")))
    assert f"'source/{keys['source']}' is a source artifact; name an evaluate artifact" in line
    assert not (env / "x.json").exists()


def test_gc_removes_planted_symlinks_themselves_and_says_removed_only_when_gone(env, capfd):
    """Garbage that is a symlink (into a victim folder, to a victim file, dangling) is unlinked, the
    victims are untouched, their size is not counted, and each "removed" line names a path that is gone."""
    store = env / "store"
    keys = build_toy_store(store)
    victim = env / "victim"
    victim.mkdir()
    (victim / "precious.txt").write_text("keep me")
    tmp = store / "double" / ".tmp"
    tmp.mkdir(parents=True, exist_ok=True)
    planted = [tmp / f"{keys['double']}-0000link", tmp / f"{keys['double']}-1111file",
               tmp / f"{keys['double']}-2222dead"]
    planted[0].symlink_to(victim)
    planted[1].symlink_to(victim / "precious.txt")
    planted[2].symlink_to(env / "nowhere")
    damaged = store / "source" / ".damaged"
    damaged.mkdir(parents=True, exist_ok=True)
    (damaged / "x-1-abcdef").symlink_to(Path("/"))  # sizing must not walk the whole disk
    planted.append(damaged / "x-1-abcdef")
    rc, out, err = kept_main(capfd, "--store", str(store), "gc", "--pipeline", TOY, *NO_DELAY, "--yes")
    assert rc == 0, err
    for link in planted:
        assert f"removed  {link}  (" in out and "(interrupted build, 0.00 MB)" in out, out
        assert not os.path.lexists(link)
    assert (victim / "precious.txt").read_text() == "keep me" and Path("/").is_dir()
    assert f"removed {len(planted)} of {len(planted)}" in err


def test_gc_says_could_not_remove_when_a_removal_fails(env, capfd, monkeypatch):
    store = env / "store"
    keys = build_toy_store(store)
    leftover = store / "double" / ".tmp" / f"{keys['double']}-0123abcd"
    leftover.mkdir(parents=True)
    (leftover / "half.json").write_text("[1,")
    import shutil

    monkeypatch.setattr(shutil, "rmtree", lambda *a, **kw: None)  # as a read-only store would leave it
    rc, out, err = kept_main(capfd, "--store", str(store), "gc", "--pipeline", TOY, *NO_DELAY, "--yes")
    assert rc == 0 and f"could not remove (still there)  {leftover}" in out and "removed 0 of 1" in err, (out, err)
    assert leftover.is_dir()


def test_a_hostile_yaml_value_in_the_store_root_config_is_not_echoed_whole(env, capfd):
    """A 1 MB string in a typed field: the error echoes a bounded prefix, not the value."""
    path = env / "long.yaml"
    path.write_text(json.dumps({"encoder": {"epochs": "x" * 900_000}}))
    line = _one_kept_line(*kept_main(capfd, "plan", "--config", str(path)))
    assert "encoder.epochs" in line


def test_any_error_message_is_bounded_whatever_it_quotes(env, capfd, monkeypatch):
    """The CLI's last line of defence: a StageInputError quoting a megabyte of data prints 2,000 characters."""
    from flows import cli
    from kept_lib.engine.stage_api import StageInputError

    def quoting(args):
        raise StageInputError("clip " + "x" * 1_000_000 + " is bad\n" * 50)  # 50 lines, the first 1 MB long

    monkeypatch.setitem(cli.COMMANDS, "plan", quoting)
    rc, out, err = kept_main(capfd, "plan")
    lines = err.splitlines()
    assert rc == 2 and lines[0].startswith("kept: clip xxx") and len(lines) == cli.MAX_MESSAGE_LINES + 1
    assert all(len(ln) < cli.MAX_MESSAGE_LINE_CHARS + 100 for ln in lines) and "characters)" in lines[0]
    assert lines[-1] == f"  ... and {50 - cli.MAX_MESSAGE_LINES} more lines"


def test_kept_score_refuses_a_parquet_that_unpacks_past_the_limit(env, capfd, monkeypatch):
    """A Parquet of repeated values encodes ~1000x: its footer's row and value counts are checked before reading."""
    import pandas as pd

    from kept_lib.evaluation import export

    monkeypatch.setattr(export, "MAX_PREDICTION_ROWS", 1_000)  # so the test file stays small
    rows = env / "rows.parquet"
    pd.DataFrame({"sample_token": ["t"] * 1_001, "pred_x": [[0.0] * 6] * 1_001,
                  "pred_y": [[0.0] * 6] * 1_001}).to_parquet(rows)
    assert "1,001 rows, 13,013 values: more than a predictions file may hold" in _one_kept_line(
        *kept_main(capfd, "score", str(rows)))
    values = env / "values.parquet"  # one row whose lists hold 10,000 values each: 4 kB on disk
    pd.DataFrame({"sample_token": ["t"], "pred_x": [[0.0] * 10_000], "pred_y": [[0.0] * 10_000]}).to_parquet(values)
    assert values.stat().st_size < 10_000
    assert "1 rows, 20,001 values" in _one_kept_line(*kept_main(capfd, "score", str(values)))
    pd.DataFrame({"sample_token": ["t"], "x": [1.0]}).to_parquet(env / "cols.parquet")
    assert "missing columns ['pred_x', 'pred_y']" in _one_kept_line(*kept_main(capfd, "score", str(env / "cols.parquet")))

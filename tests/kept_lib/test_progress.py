"""Long stages are not silent (issue 37 point 2): plain progress lines off a terminal, with the loop's own
status and an ETA, on stderr when the CLI asks for them, once."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest

from kept_lib.engine import progress
from kept_lib.engine.progress import eta_text, progress_line, set_console_lines, track

REPO = Path(__file__).parents[2]


@pytest.fixture
def console_lines():
    set_console_lines(True)
    yield
    set_console_lines(False)


def test_off_a_terminal_each_line_names_count_rate_status_and_eta(console_lines, capsys, caplog):
    losses = []
    with caplog.at_level(logging.INFO, logger="kept.test"):
        for i in track(range(4), desc="encoder epoch 1/3", log=logging.getLogger("kept.test"), every_s=0,
                       status=lambda: f"loss {losses[-1]:.2f}" if losses else ""):
            losses.append(1.0 / (i + 1))
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 4 and all(line.startswith("  encoder epoch 1/3: ") for line in lines)
    assert [line.split(": ", 1)[1].split(",")[0] for line in lines] == ["1/4 (25%)", "2/4 (50%)", "3/4 (75%)", "4/4 (100%)"]
    # the status is read after the item was processed: the loss of that step
    assert [line.split(", ")[2] for line in lines] == ["loss 1.00", "loss 0.50", "loss 0.33", "loss 0.25"]
    assert all("ETA" in line for line in lines[:3]) and "ETA" not in lines[3]  # nothing left: no ETA
    assert [r.getMessage() for r in caplog.records] == [line.strip() for line in lines]  # the same lines, logged


def test_without_console_lines_only_the_log_gets_them_and_disabled_says_nothing(capsys, caplog):
    with caplog.at_level(logging.INFO, logger="kept.test"):
        assert list(track(range(3), desc="x", log=logging.getLogger("kept.test"), every_s=0)) == [0, 1, 2]
        assert list(track(range(3), desc="y", enabled=False, log=logging.getLogger("kept.test"), every_s=0)) == [0, 1, 2]
    assert capsys.readouterr().err == ""
    assert [r.getMessage().split(",")[0] for r in caplog.records] == ["x: 1/3 (33%)", "x: 2/3 (67%)", "x: 3/3 (100%)"]


def test_a_loop_shorter_than_the_interval_prints_nothing(console_lines, capsys):
    assert sum(track(range(100), desc="quick", every_s=3600)) == 4950
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("seconds,text", [(0.4, "0 s"), (37, "37 s"), (60, "1 min 00 s"), (245, "4 min 05 s"),
                                          (3720, "1 h 02 min")])
def test_eta_text(seconds, text):
    assert eta_text(seconds) == text


def test_progress_line_eta_is_what_remains_at_the_rate_so_far():
    assert progress_line("s", 10, 40, 5.0) == "s: 10/40 (25%), 2.0/s, ETA 15 s"
    assert progress_line("s", 7, None, 2.0, "loss 3") == "s: 7, 3.5/s, loss 3"


def _cli_then_log(*cli_args: str) -> str:
    """stderr of `kept CLI_ARGS` in a fresh process, followed by one DEBUG line of a library and one INFO
    line of kept's own."""
    code = ("import logging, sys; from flows.cli import main; main(list(sys.argv[1:])); "
            "logging.getLogger('websockets.client').debug('LIBRARY-DEBUG'); "
            "logging.getLogger('kept.encoder').info('KEPT-INFO'); "
            "from kept_lib.engine import progress; print('console lines', progress._CONSOLE.on, file=sys.stderr)")
    done = subprocess.run([sys.executable, "-c", code, *cli_args], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stderr


def test_verbose_shows_kept_info_but_no_library_debug_and_quiet_shows_progress_lines_instead(tmp_path):
    verbose = _cli_then_log("-v", "--store", str(tmp_path), "config")
    assert "KEPT-INFO" in verbose and "LIBRARY-DEBUG" not in verbose and "console lines False" in verbose
    quiet = _cli_then_log("--store", str(tmp_path), "config")
    assert "KEPT-INFO" not in quiet and "LIBRARY-DEBUG" not in quiet and "console lines True" in quiet
    assert progress._CONSOLE.on is False  # this process untouched

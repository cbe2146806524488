"""The README's demo figures are the results file's: the marked block is generated from docs/results.json."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from kept_lib.results import BEGIN, BLOCK_COLUMNS, END, read_block, read_results, render_block, replace_block, spread_of
from kept_lib.engine.store import StoreError

REPO = Path(__file__).parents[2]
REGENERATE = "regenerate with `kept results --from docs/results.json --readme README.md`"


def _block_numbers(block: str) -> dict[tuple[str, str, str], float]:
    """(protocol, method, column) -> value of every table cell in the block, parsed from the Markdown alone."""
    numbers, protocol = {}, None
    for line in block.splitlines():
        if m := re.match(r"^(\w+) \(L2 in m", line):
            protocol = m.group(1)
        cells = [c.strip() for c in line.strip("|").split("|")] if line.startswith("| ") else []
        if protocol and cells and cells[0] not in ("method",) and not cells[0].startswith("---"):
            for col, text in zip(BLOCK_COLUMNS, cells[1:]):
                if text != "–":
                    numbers[(protocol, cells[0].rstrip("*†?"), col)] = float(text)  # the name without its marks
    return numbers


def test_readme_figures_are_the_results_file():
    results = read_results(REPO / "docs" / "results.json")
    block = read_block((REPO / "README.md").read_text(encoding="utf-8"))
    assert block is not None, f"README.md has no {BEGIN} ... {END} block"
    numbers = _block_numbers(block)
    assert numbers, "the README block quotes no figure"
    for (protocol, method, col), value in numbers.items():
        assert value == pytest.approx(results["metrics"][protocol][method][col], abs=0.005), ((protocol, method, col), REGENERATE)
    kept_rows = {k for k in numbers if k[1] == "KEPT"}
    assert len(kept_rows) == len(BLOCK_COLUMNS)  # KEPT's row is there, complete
    assert results["run"]["key"][:12] in block and results["run"]["config_digest"] in block
    assert block == render_block(results), REGENERATE  # nothing hand-edited in the block either
    if results.get("input_protocols"):  # every row names what it reads, with the paper's marks
        assert "KEPT input protocol:" in block and "`*` = uses ego status" in block


def test_docs_quote_no_demo_l2_figure_outside_the_block():
    """The figures of issue 21 (5.65 / 6.24 / 6.25 / 6.90 m) came from hand-typed docs: they must not come back."""
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    outside = readme.replace(read_block(readme) or "", "")
    assert not re.search(r"KEPT[^|\n]*\d+\.\d+ m", outside)
    finetune = (REPO / "docs" / "finetune.md").read_text(encoding="utf-8")
    assert "**6.90**" not in finetune and "README" in finetune


def test_spread_is_over_the_runs_that_have_the_value():
    a = {"p": {"KEPT": {"L2_avg": 5.0, "n_samples": 6}}}
    b = {"p": {"KEPT": {"L2_avg": 7.0}}}
    c = {"p": {"KEPT": {"L2_avg": None}}}
    s = spread_of([a, b, c])["p"]["KEPT"]
    assert set(s) == {"L2_avg"} and (s["L2_avg"]["n"], s["L2_avg"]["min"], s["L2_avg"]["max"]) == (2, 5.0, 7.0)
    assert spread_of([a])["p"]["KEPT"]["L2_avg"]["std"] is None


def test_replace_block_needs_exactly_one_block():
    assert replace_block(f"a\n{BEGIN}\nold\n{END}\nb", f"{BEGIN}\nnew\n{END}") == f"a\n{BEGIN}\nnew\n{END}\nb"
    for text in ("no markers", f"{BEGIN}{END}{BEGIN}{END}", f"{END}{BEGIN}"):
        with pytest.raises(StoreError, match="exactly one"):
            replace_block(text, "x")


def test_block_marks_each_row_with_its_input_protocol():
    results = read_results(REPO / "docs" / "results.json")
    results = {**results, "input_protocols": {m: "no_command" for methods in results["metrics"].values() for m in methods}}
    results["input_protocols"]["KEPT"] = "paper_ego"
    block = render_block(results)
    assert "| KEPT*† |" in block and "KEPT input protocol: `paper_ego`" in block
    assert "| stay_still |" in block  # no_command: no mark
    numbers = _block_numbers(block)
    assert ("uniad_noavg", "KEPT", "L2_avg") in numbers


def test_block_names_the_kept_decoding():
    results = read_results(REPO / "docs" / "results.json")
    results = {**results, "provenance": {**results["provenance"], "decoding": "greedy, JSON grammar on, X"}}
    assert "KEPT decoding: greedy, JSON grammar on, X." in render_block(results)
    results["provenance"].pop("decoding")
    assert "KEPT decoding" not in render_block(results)  # a results file from before the decoding was recorded

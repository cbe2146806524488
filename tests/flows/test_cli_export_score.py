"""`kept export-predictions` and `kept score` through the command line."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from _inprocess import isolate_env, kept_main
from _smoke import kept, last_run


def test_score_a_malformed_file_exits_2_with_one_line(tmp_path, monkeypatch, capfd):
    """In this process (no interpreter or Prefect start-up: nothing is killed or run concurrently)."""
    isolate_env(monkeypatch, tmp_path / "store", tmp_path / "prefect")
    (tmp_path / "bad.json").write_text("{\"tok\": [[1, 2], ")
    rc, _, err = kept_main(capfd, "score", str(tmp_path / "bad.json"))
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines[-1].startswith("kept: ") and "bad.json: not a JSON file" in lines[-1], err
    assert "Traceback" not in err


@pytest.mark.slow
@pytest.mark.prefect
@pytest.mark.parametrize("frame", ["ego", "lidar"])
def test_export_then_score_reproduces_the_evaluate_table(full_store, prefect_home, tmp_path, frame):
    out = tmp_path / f"kept_{frame}.json"
    kept(full_store, prefect_home, "export-predictions", "--out", str(out), "--frame", frame)
    obj = json.loads(out.read_text())
    assert obj and all(len(v) == 6 for v in obj.values())
    proc = kept(full_store, prefect_home, "score", str(out), "--frame", frame, "--label", "KEPT")
    ev = full_store / "evaluate" / last_run(full_store)["evaluate"]["key"]
    table = pd.read_parquet(ev / "table.parquet")
    for _, row in table[table.method == "KEPT"].iterrows():
        line = next(ln for ln in proc.stdout.splitlines() if ln.startswith(f"| {row.protocol} | KEPT"))
        cells = [c.strip() for c in line.strip("|").split("|")]  # protocol, method, inputs, L2 x4, Col x4, ...
        assert cells[3:7] == [f"{row[c]:.2f}" for c in ("L2_1s", "L2_2s", "L2_3s", "L2_avg")], line
        if frame == "ego":  # the ego frame is the evaluate frame: every figure is the same
            assert cells[7:11] == [f"{row[c]:.2f}" for c in ("Col_1s", "Col_2s", "Col_3s", "Col_avg")], line
        else:  # a LiDAR-frame file carries no heading: its inverse is approximate, so a grid hit on a cell
            # boundary can flip (docs/evaluation.md, export); the rates stay within a percentage point
            for c, cell in zip(("Col_1s", "Col_2s", "Col_3s", "Col_avg"), cells[7:11]):
                assert float(cell) == pytest.approx(row[c], abs=1.0), (c, line)

"""`kept run` on the real KEPT config with bad values: exit code 2 and a message naming the field or path."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).parents[2]


def _kept(tmp_path: Path, *args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "KEPT_ARTIFACTS": str(tmp_path / "store"), "PREFECT_HOME": str(tmp_path / "prefect"),
           "PYTHONPATH": str(REPO)}
    env.pop("PREFECT_API_URL", None)
    return subprocess.run([sys.executable, "-m", "flows.cli", *args], env=env, cwd=tmp_path, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.parametrize("override, named", [
    ("encoder.epochs=-1", "encoder.epochs"),
    ("clips.verify_images=sometimes", "clips.verify_images"),
    ("split.proportions.finetune=-1", "split.proportions"),
    ("encoder.no_such_field=1", "encoder.no_such_field"),
])
def test_invalid_config_value_exits_2_naming_the_field(tmp_path, override, named):
    proc = _kept(tmp_path, "run", override, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert named in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert not (tmp_path / "store").exists()  # refused before anything ran


@pytest.mark.slow
@pytest.mark.prefect
def test_wrong_model_path_exits_2_naming_the_path(tmp_path):
    proc = _kept(tmp_path, "run", "--stage", "backbone", "vlm.model=/nonexistent/Qwen2-VL-2B-Instruct")
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "VLM checkpoint directory /nonexistent/Qwen2-VL-2B-Instruct does not exist" in proc.stderr


def test_preflight_names_every_missing_input_at_once(tmp_path, monkeypatch, capfd):
    """A real-data config with a wrong dataroot and a wrong model folder: one `kept:` line naming both,
    before anything runs (in this process: nothing is killed or run concurrently)."""
    from _inprocess import isolate_env, kept_main

    isolate_env(monkeypatch, tmp_path / "store", tmp_path / "prefect")
    rc, _, err = kept_main(capfd, "run", "--config", str(REPO / "configs" / "nuscenes.yaml"),
                           f"dataset.dataroot={tmp_path / 'no-nuscenes'}", f"vlm.model={tmp_path / 'no-model'}")
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("kept: "), err
    assert str(tmp_path / "no-nuscenes") in lines[0] and str(tmp_path / "no-model") in lines[0]
    assert not (tmp_path / "store").exists()

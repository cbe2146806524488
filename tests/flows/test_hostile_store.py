"""Issue 36's reproducer on a smoke store built up to clips: a clip whose ``front_paths`` is edited to
``../../etc/passwd`` (its size, sha256 and the manifest's files_digest updated, so reuse accepts the clips
artifact) stops the encoder with one `kept:` line naming the file, the clip and the field; /etc/passwd is
never decoded as a frame."""

from __future__ import annotations

import hashlib
import json

import pandas as pd
import pytest
from _smoke import kept, last_run

from kept_lib.engine.artifact_keys import files_digest

pytestmark = [pytest.mark.slow, pytest.mark.prefect]


def test_a_clip_path_out_of_the_dataroot_stops_the_encoder_with_one_line(tmp_path, prefect_home):
    store = tmp_path / "store"
    kept(store, prefect_home, "run", "--until", "clips")
    clips = store / "clips" / last_run(store)["clips"]["key"]
    table = clips / "encoder.parquet"
    df = pd.read_parquet(table)
    paths = list(df.at[0, "front_paths"])
    paths[0] = "../" * 40 + "etc/passwd"
    df.at[0, "front_paths"] = paths
    df.to_parquet(table)
    manifest = json.loads((clips / "manifest.json").read_text())
    manifest["files"]["encoder.parquet"] = {"size": table.stat().st_size,
                                            "sha256": hashlib.sha256(table.read_bytes()).hexdigest()}
    manifest["files_digest"] = files_digest(manifest["files"])
    (clips / "manifest.json").write_text(json.dumps(manifest))

    proc = kept(store, prefect_home, "run", "--until", "encoder", check=False)
    assert proc.returncode == 2, proc.stderr[-4000:]
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in proc.stderr and all(ln.startswith(("kept: ", "  ")) for ln in lines), proc.stderr[-4000:]
    assert lines[-1].startswith(f"kept: clips/{clips.name}/encoder.parquet, clip_id {df.at[0, 'clip_id']!r}, "
                                "field front_paths: path '../../"), lines[-1]
    assert "resolves to /etc/passwd, outside the dataroot" in lines[-1]

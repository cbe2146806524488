"""A copied or moved store keeps working (issue 37 point 8): manifests name paths inside the store relative
to its root, never the absolute folder they were made in."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from kept_lib.engine.artifact_keys import artifact_key
from kept_lib.engine.manifest import store_relative
from kept_lib.engine.store import ArtifactStore


def _fields(stage: str, parents: dict[str, str]) -> tuple[str, dict]:
    fields = {"parents": parents, "config": {"a": 1}, "code_version": "v1", "code_modules": [], "entry": "m:f"}
    return artifact_key(stage, "v1", fields["config"], parents), fields


def _build_like_a_trainer(out: Path, ckpt: Path) -> dict:
    """What the LoRA recipe returns: its checkpoint folder, a file it wrote, and paths outside the store."""
    (out / "model").mkdir()
    (out / "model" / "weights.bin").write_bytes(b"\x01" * 8)
    return {"checkpoint_dir": str(ckpt), "model": str(out / "model"), "dataroot": "/data/sets/nuscenes",
            "nested": {"files": [str(out / "model" / "weights.bin"), "not a path"]}, "n": 3}


def _strings(value) -> list[str]:
    if isinstance(value, dict):
        return [s for v in value.values() for s in _strings(v)]
    if isinstance(value, list):
        return [s for v in value for s in _strings(v)]
    return [value] if isinstance(value, str) else []


def test_summary_paths_inside_the_store_are_relative_to_its_root(tmp_path):
    store = ArtifactStore(tmp_path / "store")
    key, fields = _fields("stage_a", {})
    view, _ = store.compute("stage_a", key, _build_like_a_trainer, fields)
    summary = view.manifest["summary"]
    assert summary["checkpoint_dir"] == f"_checkpoints/stage_a/{key}"
    assert summary["model"] == f"stage_a/{key}/model"  # where the file is now, not the temporary build folder
    assert (store.root / summary["nested"]["files"][0]).is_file()
    assert summary["dataroot"] == "/data/sets/nuscenes" and summary["nested"]["files"][1] == "not a path"
    assert summary["n"] == 3
    raw = (view.path / "manifest.json").read_text()
    assert str(store.root) not in raw  # no absolute path of the store anywhere in the manifest


def test_a_path_beside_the_store_with_the_same_prefix_is_left_alone(tmp_path):
    root = tmp_path / "store"
    built, final = root / "s" / ".tmp" / "k-1", root / "s" / "k"
    assert store_relative(str(tmp_path / "store2" / "x"), root, built, final) == str(tmp_path / "store2" / "x")
    assert store_relative(str(root / "s" / ".tmp" / "k-1" / "f"), root, built, final) == "s/k/f"
    assert store_relative({"a": [str(root / "_runs")]}, root, built, final) == {"a": ["_runs"]}


def test_a_copied_store_serves_verifies_and_builds_on_from_the_copy(tmp_path):
    original = ArtifactStore(tmp_path / "made-here")
    parent_key, parent_fields = _fields("stage_a", {})
    original.compute("stage_a", parent_key, _build_like_a_trainer, parent_fields)
    copy_root = tmp_path / "elsewhere" / "store"
    shutil.copytree(original.root, copy_root)
    shutil.rmtree(original.root)  # the folder it was made in is gone
    copy = ArtifactStore(copy_root)
    assert [problems for _, problems in copy.verify()] == [[]]
    view, status = copy.compute("stage_a", parent_key, lambda o, c: (_ for _ in ()).throw(AssertionError("rebuilt")),
                                parent_fields)
    assert status == "reused" and (copy.root / view.summary["model"] / "weights.bin").is_file()
    child_key, child_fields = _fields("stage_b", {"stage_a": parent_key})

    def child(out: Path, ckpt: Path) -> dict:
        parent = copy.view("stage_a", parent_key)
        (out / "copied.bin").write_bytes((copy.root / parent.summary["model"] / "weights.bin").read_bytes())
        return {"checkpoint_dir": str(ckpt)}

    made, status = copy.compute("stage_b", child_key, child, child_fields)
    assert status == "computed" and made.summary["checkpoint_dir"] == f"_checkpoints/stage_b/{child_key}"
    assert all(not problems for _, problems in copy.verify())
    for manifest in copy.iter_manifests():
        assert not any(str(tmp_path) in s for s in _strings(json.loads(json.dumps(manifest)))), manifest["stage"]

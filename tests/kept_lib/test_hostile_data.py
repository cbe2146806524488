"""Paths read from data never lead a stage outside its root (issue 36, point 3).

A clips table or a dataroot from anyone can name ``../../../../etc/passwd``, an absolute path, or a path
through a symlink out of the root. Every such path stops the stage with one StageInputError naming the
file, the row and the field, before anything outside the root is opened.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from kept_lib.dataset.paths import RootedPaths, check_table_paths, path_inside
from kept_lib.engine.stage_api import ArtifactView, StageContext, StageInputError

sys.path.insert(0, str(Path(__file__).parent / "video_encoder"))
from _encoder_helpers import tiny_train_config, write_world  # noqa: E402

UP = "../" * 40  # more '..' than any temporary folder is deep: reaches /


def _root_with_links(tmp_path: Path) -> Path:
    """root/samples/a.jpg, root/samples/out.jpg -> ../../secret, root/escape -> tmp_path, root/inner -> samples."""
    root = tmp_path / "root"
    (root / "samples").mkdir(parents=True)
    (root / "samples" / "a.jpg").write_bytes(b"\xff\xd8\xff")
    (tmp_path / "secret").write_text("not yours")
    (root / "samples" / "out.jpg").symlink_to(tmp_path / "secret")
    (root / "escape").symlink_to(tmp_path)
    (root / "inner").symlink_to(root / "samples")
    return root


@pytest.mark.parametrize("relative, why", [
    ("../../../../etc/passwd", "outside the dataroot"),
    (UP + "etc/passwd", "resolves to /etc/passwd, outside the dataroot"),
    ("/etc/passwd", "absolute path"),
    ("samples/out.jpg", "outside the dataroot"),  # a symlinked file pointing out
    ("escape/secret", "outside the dataroot"),  # a symlinked folder pointing out
    ("samples/../../secret", "outside the dataroot"),
    ("", "empty"),
    ("samples/a\x00.jpg", "NUL"),
])
def test_a_path_that_leaves_the_root_is_refused_naming_where_it_was_read(tmp_path, relative, why):
    root = _root_with_links(tmp_path)
    with pytest.raises(StageInputError, match=why) as e:
        path_inside(root, relative, "clips/k/encoder.parquet, clip 'c', field front_paths")
    assert str(e.value).startswith("clips/k/encoder.parquet, clip 'c', field front_paths: path ")
    assert "\n" not in str(e.value)


def test_paths_inside_the_root_resolve_to_the_file_itself(tmp_path):
    root = _root_with_links(tmp_path)
    target = (root / "samples" / "a.jpg").resolve()
    for relative in ("samples/a.jpg", "./samples/a.jpg", "inner/a.jpg", "samples/../samples/a.jpg"):
        assert path_inside(root, relative, "t") == target
    # the root itself may be a symlink (a dataroot on another disk): what counts is what lies under it
    (tmp_path / "alias").symlink_to(root)
    assert path_inside(tmp_path / "alias", "samples/a.jpg", "t") == target
    assert path_inside(root, "samples/not-yet.jpg", "t") == root.resolve() / "samples" / "not-yet.jpg"


def test_rooted_paths_agree_with_resolving_each_path_whole(tmp_path):
    """Property: the folder-cached check refuses exactly the paths whose fully resolved form leaves the
    root (the naive oracle: ``Path.resolve`` of the whole joined path), on random paths over a tree of
    folders, '..', '.', and symlinks that stay inside or lead out."""
    root = _root_with_links(tmp_path)
    (root / "samples" / "deep").mkdir()
    (root / "samples" / "deep" / "up").symlink_to(root)  # inside: a loop back to the root
    segments = ["samples", "deep", "a.jpg", "out.jpg", "escape", "inner", "up", "..", ".", "secret", "x"]
    rng = np.random.RandomState(0)
    real_root = root.resolve()
    rooted = RootedPaths(root)
    refused = 0
    for _ in range(600):
        relative = "/".join(rng.choice(segments, size=rng.randint(1, 6)))
        resolved = (root / relative).resolve()
        inside = resolved == real_root or real_root in resolved.parents
        why, _real = rooted.problem(relative)
        assert (why is None) == inside, (relative, resolved, why)
        refused += why is not None
    assert 50 < refused < 550  # both outcomes were exercised


def test_a_long_hostile_path_is_echoed_shortened(tmp_path):
    with pytest.raises(StageInputError) as e:
        path_inside(tmp_path, "../" * 100_000 + "etc/passwd", "clips/k/val.parquet, field front_paths")
    assert len(str(e.value)) < 1_000 and "characters" in str(e.value)


def test_check_table_paths_names_the_file_the_row_and_the_field(tmp_path):
    root = _root_with_links(tmp_path)
    table = pd.DataFrame({"clip_id": ["c1", "c2"],
                          "front_paths": [["samples/a.jpg"] * 2, ["samples/a.jpg", "samples/a.jpg"]],
                          "surround_paths": [["samples/a.jpg"], [UP + "etc/passwd"]]})
    with pytest.raises(StageInputError) as e:
        check_table_paths(root, table, "clips/k/finetune.parquet")
    assert str(e.value).startswith("clips/k/finetune.parquet, clip_id 'c2', field surround_paths: path "
                                   f"'{UP}etc/passwd' resolves to /etc/passwd, outside the dataroot")
    check_table_paths(root, table.iloc[:1], "clips/k/finetune.parquet")  # the clean row passes


# ------------------------------------------------------------------ the stages that open paths from data


def _encoder_context(tmp_path, root, clips) -> StageContext:
    ds = tmp_path / "artifacts" / "dataset" / "k1"
    ds.mkdir(parents=True)
    (ds / "dataroot.json").write_text(json.dumps({"dataroot": str(root), "relative": False,
                                                  "version": "v1.0-mini", "source": "nuscenes"}))
    cl = tmp_path / "artifacts" / "clips" / "k2"
    cl.mkdir(parents=True)
    clips[clips.scene_name != "scene-2"].to_parquet(cl / "encoder.parquet")
    clips[clips.scene_name == "scene-2"].to_parquet(cl / "val.parquet")
    clips.to_parquet(cl / "kb.parquet")
    out = tmp_path / "out"
    out.mkdir()
    return StageContext(stage="encoder", config=tiny_train_config(epochs=1), out_dir=out, show_progress=False,
                        parents={"dataset": ArtifactView("dataset", "k1", ds, {}),
                                 "clips": ArtifactView("clips", "k2", cl, {})})


@pytest.fixture
def opened(monkeypatch):
    """Every path PIL opens in this test."""
    from PIL import Image

    paths: list[str] = []
    real_open = Image.open

    def recording_open(fp, *a, **kw):
        paths.append(os.fspath(fp) if isinstance(fp, (str, os.PathLike)) else repr(fp))
        return real_open(fp, *a, **kw)

    monkeypatch.setattr(Image, "open", recording_open)
    return paths


@pytest.mark.parametrize("attack", ["traversal", "absolute", "symlink"])
def test_the_encoder_stage_stops_on_a_frame_path_out_of_the_dataroot(tmp_path, attack, opened):
    from kept_lib.video_encoder.stage import run_encoder_stage

    root, clips = write_world(tmp_path / "world", scenes=3)
    outside = tmp_path / "outside.jpg"
    (root / clips.front_paths[0][0]).rename(outside)  # a real image, so only the check can stop the read
    hostile = {"traversal": UP + str(outside).lstrip("/"), "absolute": str(outside),
               "symlink": "samples/CAM_FRONT/link.jpg"}[attack]
    if attack == "symlink":
        (root / hostile).symlink_to(outside)
    clips.at[0, "front_paths"] = [hostile, *clips.front_paths[0][1:]]
    with pytest.raises(StageInputError) as e:
        run_encoder_stage(_encoder_context(tmp_path, root, clips))
    assert str(e.value).startswith("clips/k2/encoder.parquet, clip_id 'scene-0/tok2', field front_paths: path ")
    assert not any("outside" in p for p in opened) and not opened  # refused before any frame was opened


def test_the_frame_loaders_refuse_a_path_out_of_the_dataroot_on_their_own(tmp_path):
    """Library callers that skip the stage's table check (embed_clips, FrameCache) are guarded too."""
    from kept_lib.video_encoder.data import FrameCache
    from kept_lib.video_encoder.embed import embed_frames
    from kept_lib.video_encoder.model import tfsf_encoder_test

    root, clips = write_world(tmp_path / "world", scenes=1)
    with pytest.raises(StageInputError, match="front_paths: path '(../)+etc/passwd' resolves to /etc/passwd"):
        FrameCache(root, (8, 8)).get(UP + "etc/passwd")
    with pytest.raises(StageInputError, match="absolute path"):
        embed_frames(tfsf_encoder_test(), ["/etc/passwd"], root)


def test_a_prompt_image_out_of_the_dataroot_is_refused(tmp_path, opened):
    from kept_lib.vlm.scene_inputs import scene_from_clip_row

    root, clips = write_world(tmp_path / "world", scenes=1, frames_per_scene=8, clip_frames=7)
    row = clips.iloc[0].to_dict()
    row.update(hist_x=[0.0] * 7, hist_y=[0.0] * 7, hist_speed=[0.0] * 7, speed_mps=0.0, accel_x=0.0,
               accel_y=0.0, yaw_rate=0.0, surround_paths=["/etc/passwd"] * 6)
    with pytest.raises(StageInputError, match=r"clip 'scene-0/tok6', field surround_paths: path '/etc/passwd' is an "
                                              "absolute path"):
        scene_from_clip_row(row, root, (16, 16), load_surround=True, load_front=False)
    assert not opened


def test_the_clips_stage_refuses_a_sample_data_filename_out_of_the_dataroot(tmp_path):
    from kept_lib.clips.config import ClipsConfig
    from kept_lib.clips.image_checks import find_bad_images

    root = _root_with_links(tmp_path)
    paths = np.array([["samples/a.jpg", "samples/out.jpg"]], dtype=object)
    with pytest.raises(StageInputError, match=r"sample_data.json, field filename: path 'samples/out.jpg' resolves "
                                              r"to .*secret, outside the dataroot"):
        find_bad_images(root, paths, ClipsConfig())


@pytest.mark.parametrize("base, why", [
    ({"stage": "..", "key": "outside"}, "outside the artifact store"),
    ({"stage": "../../etc", "key": "x"}, "must be plain names"),
    ({"stage": "stage_a", "key": 5}, "must be plain names"),
    ("not an object", "has no 'adapter_base' object"),
])
def test_a_lineage_file_cannot_name_a_base_model_outside_the_store(tmp_path, base, why):
    """keep-one-adapter mode walks lineage.json's adapter_base to the base model; the names are data."""
    from kept_lib.finetune.config import StageBConfig
    from kept_lib.finetune.start_model import LINEAGE_FILE, resolve_start
    from kept_lib.vlm.config import VLMConfig

    parent = tmp_path / "store" / "stage_a" / "k1"
    (parent / "model").mkdir(parents=True)
    (parent / "adapter").mkdir()
    (parent / LINEAGE_FILE).write_text(json.dumps({"adapter_base": base}))
    (tmp_path / "outside").mkdir()  # <store>/.. /outside: a folder that exists, outside the store
    (tmp_path / "outside" / "model").mkdir()
    cfg = StageBConfig(merge_previous=False, trainable={"language_model": "lora"})
    with pytest.raises(StageInputError, match=why) as e:
        resolve_start(ArtifactView("stage_a", "k1", parent, {}), cfg, VLMConfig())
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("version", ["../../etc", "v1.0/../../x", "..", "", 3])
def test_a_dataset_artifact_cannot_move_its_table_folder_out_of_the_dataroot(tmp_path, version):
    """<dataroot>/<version>/ is where every table is read: dataroot.json's version is a folder name."""
    from kept_lib.dataset import get_dataroot

    (tmp_path / "art" / "nuscenes").mkdir(parents=True)
    (tmp_path / "art" / "dataroot.json").write_text(json.dumps({"dataroot": "nuscenes", "version": version}))
    with pytest.raises(StageInputError, match="field 'version' must be a folder name"):
        get_dataroot(ArtifactView("dataset", "k", tmp_path / "art", {}))


def test_the_dataset_config_takes_only_a_folder_name_as_version():
    from pydantic import ValidationError

    from kept_lib.dataset.config import DatasetConfig

    assert DatasetConfig(source="nuscenes", dataroot="/data", version="v1.0-trainval").version == "v1.0-trainval"
    with pytest.raises(ValidationError, match="plain folder name"):
        DatasetConfig(source="nuscenes", dataroot="/data", version="../../etc")

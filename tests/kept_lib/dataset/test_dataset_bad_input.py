"""Bad input to the dataset stage and its accessors: damaged tables, and dataroot.json path traversal."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest

from kept_lib.dataset import get_dataroot
from kept_lib.dataset.check import check_dataroot
from kept_lib.engine.stage_api import ArtifactView, StageInputError

sys.path.insert(0, str(Path(__file__).parents[1] / "clips"))
from nuscenes_fixture import VERSION, build_fixture  # noqa: E402


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    return build_fixture(tmp_path_factory.mktemp("fixture"), write_images=False)


@pytest.fixture
def root(tmp_path, pristine):
    return Path(shutil.copytree(pristine, tmp_path / "root"))


@pytest.mark.parametrize("table", ["sample_annotation", "ego_pose", "category"])
def test_truncated_table_is_named(root, table):
    path = root / VERSION / f"{table}.json"
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(StageInputError, match=rf"nuScenes table {path} is not valid JSON .*truncated"):
        check_dataroot(root, VERSION, spot_check_files=0)


@pytest.mark.parametrize("content, why", [("{}", "must hold a JSON list"), ('[{"name": "x"}]', "record 0 is not an object with a 'token'"),
                                          ("[1, 2]", "record 0 is not an object")])
def test_invalid_table_is_named(root, content, why):
    path = root / VERSION / "sensor.json"
    path.write_text(content)
    with pytest.raises(StageInputError, match=rf"nuScenes table {path}.*{why}"):
        check_dataroot(root, VERSION, spot_check_files=0)


def test_every_missing_table_is_named_at_once(root):
    (root / VERSION / "instance.json").unlink()
    (root / VERSION / "ego_pose.json").unlink()
    with pytest.raises(StageInputError, match=r"2 table file\(s\) missing from .*: ego_pose.json, instance.json"):
        check_dataroot(root, VERSION, spot_check_files=0)


def _view(tmp_path: Path, record: dict) -> ArtifactView:
    art = tmp_path / "dataset" / "key"
    (art / "nuscenes").mkdir(parents=True)
    (art / "dataroot.json").write_text(json.dumps(record))
    return ArtifactView("dataset", "key", art)


@pytest.mark.parametrize("dataroot", ["../../etc", "nuscenes/../../..", "../key-other"])
def test_relative_dataroot_cannot_leave_the_artifact(tmp_path, dataroot):
    view = _view(tmp_path, {"dataroot": dataroot, "relative": True, "version": VERSION})
    with pytest.raises(StageInputError, match="outside the artifact folder"):
        get_dataroot(view)


def test_inconsistent_dataroot_records_are_refused(tmp_path):
    with pytest.raises(StageInputError, match="'relative' is true but dataroot '/etc' is an absolute path"):
        get_dataroot(_view(tmp_path / "a", {"dataroot": "/etc", "relative": True, "version": VERSION}))
    with pytest.raises(StageInputError, match="'relative' is false but dataroot 'data' is not an absolute path"):
        get_dataroot(_view(tmp_path / "b", {"dataroot": "data", "relative": False, "version": VERSION}))
    with pytest.raises(StageInputError, match="has no field 'version'"):
        get_dataroot(_view(tmp_path / "c", {"dataroot": "nuscenes", "relative": True}))


def test_valid_dataroot_records_resolve(tmp_path):
    view = _view(tmp_path, {"dataroot": "nuscenes", "relative": True, "version": VERSION})
    assert get_dataroot(view) == ((view.path / "nuscenes").resolve(), VERSION)
    ext = _view(tmp_path / "x", {"dataroot": str(tmp_path), "relative": False, "version": VERSION})
    assert get_dataroot(ext) == (tmp_path.resolve(), VERSION)

"""Reading a dataset artifact: where its nuScenes dataroot is, the devkit handle on it, its official splits."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import TYPE_CHECKING

from kept_lib.engine.stage_api import ArtifactView, StageInputError

if TYPE_CHECKING:
    from nuscenes.nuscenes import NuScenes

DATAROOT_JSON = "dataroot.json"
WORLD_JSON = "synthetic_world.json"  # written by kept_lib.synthetic into <dataroot>/<version>/

_cache: dict[tuple[str, str], NuScenes] = {}
_cache_lock = threading.Lock()


def get_dataroot(view: ArtifactView) -> tuple[Path, str]:
    """The dataroot and devkit version of a dataset artifact.

    Args:
        view: the finished dataset artifact.

    Returns:
        (absolute dataroot path, version). A relative dataroot (the synthetic world inside the artifact)
        is resolved against ``view.path``.

    Raises:
        StageInputError: dataroot.json is missing, lacks a field, or is inconsistent: a relative
            dataroot that resolves outside the artifact folder (path traversal, e.g. ``"../../etc"``),
            a non-relative dataroot that is not an absolute path, or a version that is not a plain folder
            name (its tables are read from ``<dataroot>/<version>/``).
    """
    where = view.path / DATAROOT_JSON
    record = view.read_json(DATAROOT_JSON)
    if not isinstance(record, dict):
        raise StageInputError(f"{where} must hold a JSON object, got {type(record).__name__}")
    for key in ("dataroot", "version"):
        if key not in record:
            raise StageInputError(f"{where} has no field {key!r}")
    raw = str(record["dataroot"])
    if not raw or "\x00" in raw:
        raise StageInputError(f"{where}: field 'dataroot' is empty or invalid ({raw!r:.200})")
    version = record["version"]
    # the table folder is <dataroot>/<version>: a name, never a path that leads elsewhere ("../../x")
    if not isinstance(version, str) or version in ("", ".", "..") or any(c in version for c in "/\\\x00"):
        raise StageInputError(f"{where}: field 'version' must be a folder name such as 'v1.0-mini', got {version!r:.200}")
    root = Path(raw)
    if record.get("relative", not root.is_absolute()):
        if root.is_absolute():
            raise StageInputError(f"{where}: 'relative' is true but dataroot {raw!r} is an absolute path")
        base = view.path.resolve()
        root = (base / root).resolve()
        if root != base and base not in root.parents:
            raise StageInputError(
                f"{where}: relative dataroot {raw!r} resolves to {root}, outside the artifact folder {base} "
                "(a relative dataroot must stay inside its artifact)"
            )
        return root, version
    if not root.is_absolute():
        raise StageInputError(f"{where}: 'relative' is false but dataroot {raw!r} is not an absolute path")
    return root.resolve(), version


def missing_nuscenes_paths(dataroot: Path, version: str) -> list[Path]:
    """Every path a nuScenes dataroot needs before the devkit can load it and is not there, all at once.

    Checked: the dataroot, its ``<version>/`` table folder and each of the 13 table files (cheap ``stat`` calls,
    so a wrong or half-unpacked download is reported in one message instead of one fix-and-rerun per file).

    Returns:
        The missing paths ([] if all are there); a missing folder stands for everything under it.
    """
    from kept_lib.dataset.constants import TABLE_NAMES

    dataroot = Path(dataroot)
    if not dataroot.is_dir():
        return [dataroot]
    table_dir = dataroot / version
    if not table_dir.is_dir():
        return [table_dir]
    return [table_dir / f"{name}.json" for name in TABLE_NAMES if not (table_dir / f"{name}.json").is_file()]


def check_nuscenes_paths(dataroot: Path, version: str) -> None:
    """Raise one StageInputError listing every path ``missing_nuscenes_paths`` finds (none: return)."""
    missing = missing_nuscenes_paths(dataroot, version)
    if not missing:
        return
    if missing == [Path(dataroot)]:
        raise StageInputError(f"nuScenes dataroot {dataroot} does not exist")
    if missing == [Path(dataroot) / version]:
        raise StageInputError(f"nuScenes version folder {missing[0]} does not exist (version={version!r})")
    names = ", ".join(p.name for p in missing)
    raise StageInputError(f"nuScenes {version}: {len(missing)} table file(s) missing from {missing[0].parent}: {names}")


def diagnose_tables(dataroot: Path, version: str) -> StageInputError | None:
    """Find the first nuScenes table file of ``<dataroot>/<version>/`` that is not a JSON list of records.

    Only called once the devkit has failed to load the folder (it parses every table; doing that here
    as well on every run would double the load time of trainval), so the error can name the file.

    Returns:
        A StageInputError naming the table file and what is wrong with it, or None if every table parses.
    """
    for path in sorted((Path(dataroot) / version).glob("*.json")):
        try:
            with open(path, encoding="utf-8") as f:
                data = json.load(f)
        except json.JSONDecodeError as e:
            return StageInputError(
                f"nuScenes table {path} is not valid JSON ({e.msg} at line {e.lineno} column {e.colno}; "
                "a truncated or damaged file?)"
            )
        except (OSError, UnicodeDecodeError) as e:
            return StageInputError(f"nuScenes table {path} cannot be read: {e}")
        if path.name == WORLD_JSON:
            continue
        if not isinstance(data, list):
            return StageInputError(f"nuScenes table {path} must hold a JSON list of records, got {type(data).__name__}")
        for i, rec in enumerate(data):
            if not isinstance(rec, dict) or "token" not in rec:
                return StageInputError(f"nuScenes table {path}: record {i} is not an object with a 'token' field")
    return None


def load_devkit(dataroot: Path, version: str) -> NuScenes:
    """``NuScenes(version, dataroot)`` (verbose off); a failure raises StageInputError naming the bad table.

    Raises:
        StageInputError: a table is not valid JSON (truncated, damaged), not a list of records, or the
            devkit refuses the folder for another reason (its message is kept).
    """
    from nuscenes.nuscenes import NuScenes

    try:
        return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except (AssertionError, KeyError, ValueError, TypeError, AttributeError, IndexError, OSError) as exc:
        # The devkit asserts on missing files and raises bare json/KeyError/TypeError on bad tables.
        raise (diagnose_tables(dataroot, version) or StageInputError(
            f"nuScenes {version} at {dataroot} does not load with the devkit: {exc!r}")) from exc


def load_nuscenes(view: ArtifactView) -> NuScenes:
    """The devkit's NuScenes object for a dataset artifact, loaded once per process (verbose off)."""
    root, version = get_dataroot(view)
    key = (str(root), version)
    with _cache_lock:
        if key not in _cache:
            _cache[key] = load_devkit(root, version)
        return _cache[key]


def _read_json_table(path: Path):
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise StageInputError(f"{path} is not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None


def get_official_splits(dataroot: Path, version: str) -> dict[str, list[str]]:
    """Official train/val/test scene names of a dataroot, restricted to the scenes it holds.

    Synthetic worlds list their own splits in ``<dataroot>/<version>/synthetic_world.json``. Real nuScenes
    uses the devkit's ``nuscenes.utils.splits.create_splits_scenes()``: ``mini_train``/``mini_val`` for
    v1.0-mini, ``train``/``val``/``test`` otherwise.

    Args:
        dataroot: the nuScenes dataroot.
        version: the table folder name.

    Returns:
        {"train": [...], "val": [...], "test": [...]} in the order the split lists them.

    Raises:
        StageInputError: the version folder or its scene table is missing.
    """
    table_dir = Path(dataroot) / version
    world = table_dir / WORLD_JSON
    if world.exists():
        splits = _read_json_table(world)
        if not isinstance(splits, dict) or not isinstance(splits.get("splits"), dict):
            raise StageInputError(f"{world} has no 'splits' mapping")
        splits = splits["splits"]
        return {name: list(splits.get(name, [])) for name in ("train", "val", "test")}
    scene_file = table_dir / "scene.json"
    if not scene_file.exists():
        raise StageInputError(f"nuScenes table {scene_file} is missing")
    try:
        present = {r["name"] for r in _read_json_table(scene_file)}
    except (TypeError, KeyError):
        raise StageInputError(f"nuScenes table {scene_file}: every record needs a 'name' field") from None
    from nuscenes.utils.splits import create_splits_scenes

    devkit = create_splits_scenes()
    if "mini" in version:
        wanted = {"train": devkit["mini_train"], "val": devkit["mini_val"], "test": []}
    else:
        wanted = {"train": devkit["train"], "val": devkit["val"], "test": devkit["test"]}
    return {name: [s for s in scenes if s in present] for name, scenes in wanted.items()}

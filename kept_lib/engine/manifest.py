"""An artifact's manifest (``manifest.json``), the system of record for lineage: what it holds, how it is
written (signed) and read (the careful way), and whether it can be the manifest of its folder::

    {"schema": 1, "stage": "clips", "key": "…", "parents": {"dataset": "…", "split": "…"},
     "config": {...resolved sections...}, "code_version": "…", "code_modules": [...],
     "files": {"val.parquet": {"size": 123, "sha256": "…"}, ...}, "files_digest": "…",
     "parent_files": {"dataset": "<its files_digest>", ...}, "created": "2026-…Z",
     "seconds": 1.2, "summary": {...}, "environment": {...}, "signature": {...}}

A manifest is trusted only if it is a JSON object that names its own folder's stage and key
(``manifest_problem``), records the inputs its key stands for (``inputs_problem``), and its key is the hash
of what it claims (``key_problem``).
"""

from __future__ import annotations

import errno
import fnmatch
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from kept_lib.engine.artifact_keys import artifact_key, canonical_json, files_digest
from kept_lib.engine.signing import SIGNATURE, sign
from kept_lib.engine.store_files import artifact_path, read_store_json

MANIFEST = "manifest.json"
MANIFEST_SCHEMA = 1


def utcnow() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def environment() -> dict[str, Any]:
    """Where an artifact was made: Python, platform, machine, the versions of the libraries that compute, and
    the numeric environment."""
    from importlib import metadata

    import platform

    from kept_lib.engine.numerics import numeric_environment

    # the machine too: results quoted from an artifact (`kept results`) name where they were measured
    env = {"python": ".".join(map(str, __import__("sys").version_info[:3])), "platform": platform.platform(),
           "machine": platform.machine(), "cpu_count": str(os.cpu_count())}
    for dist in ("torch", "transformers", "peft", "timm", "hnswlib", "nuscenes-devkit", "prefect", "numpy"):
        try:
            env[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    # what the floats depend on (mode, CPU, kernel level, threads, MKL / oneDNN / BLAS builds, GPU): two
    # artifacts of one key agree to the last digit only where these agree (docs/reproducibility.md)
    env["numerics"] = numeric_environment()
    return env


def store_relative(value: Any, root: Path, built_in: Path, final: Path) -> Any:
    """``value`` (a summary: nested dicts, lists, strings) with every path inside the store written relative
    to its root, so a copied or moved store's manifests still name their own files: ``<root>/_checkpoints/
    stage_a/<key>`` becomes ``_checkpoints/stage_a/<key>``, and a path inside the temporary build folder
    ``built_in`` the one its file has once the artifact is ``final``. Other strings stay as they are."""
    if isinstance(value, dict):
        return {k: store_relative(v, root, built_in, final) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [store_relative(v, root, built_in, final) for v in value]
    if not isinstance(value, str) or not value.startswith(os.sep):
        return value
    path = Path(value)
    for base, becomes in ((built_in, final), (root, root)):
        try:
            return str((becomes / path.relative_to(base)).relative_to(root))
        except ValueError:
            continue
    return value


def new_manifest(stage: str, key: str, manifest_fields: dict[str, Any], files: dict[str, dict[str, Any]],
                 parent_files: dict[str, str], seconds: float, summary: Any) -> dict[str, Any]:
    """The signed manifest of a just-built artifact.

    Args:
        stage: stage name.
        key: the artifact key.
        manifest_fields: parents, config, code_version, ... as the caller computed the key from them.
        files: the file table, ``{relative path: {"size", "sha256"}}``.
        parent_files: each parent's ``files_digest`` now (``parent_file_digests``).
        seconds: how long the build took.
        summary: the build's summary, its paths already store-relative (``store_relative``).
    """
    manifest = {
        "schema": MANIFEST_SCHEMA,
        "stage": stage,
        "key": key,
        **manifest_fields,
        "files": files,
        "files_digest": files_digest(files),
        "parent_files": parent_files,
        "created": utcnow(),
        "seconds": seconds,
        "summary": summary,
        "environment": environment(),
    }
    manifest[SIGNATURE] = sign(manifest)
    return manifest


def load_manifest(path: Path) -> tuple[dict[str, Any] | None, str]:
    """(manifest, "") or (None, why it is not usable): missing, unreadable, a link or not a regular file,
    too large, not JSON, not a JSON object."""
    try:
        m = read_store_json(path)
    except FileNotFoundError:
        return None, f"{path} is missing"
    except OSError as e:
        if e.errno == errno.ELOOP:
            return None, f"{path} is a symlink; refused (a manifest must be a file inside its artifact)"
        return None, f"{path} is unreadable ({e.strerror or e})"
    except ValueError as e:  # UnicodeDecodeError and json.JSONDecodeError are ValueErrors
        return None, f"{path} is not valid JSON ({str(e)[:200]})"
    if not isinstance(m, dict):
        return None, f"{path} is a JSON {type(m).__name__}, not an object"
    return m, ""


def parent_file_digests(root: Path, parents: dict[str, str]) -> dict[str, str]:
    """Each parent's ``files_digest`` as it is now (when its child is built from it)."""
    out = {}
    for name, pkey in parents.items():
        m = load_manifest(artifact_path(root, name.split("#")[0], pkey) / MANIFEST)[0]
        if m is not None and isinstance(m.get("files"), dict):
            out[name] = m.get("files_digest") or files_digest(m["files"])
    return out


def manifest_problem(m: dict[str, Any], stage: str, key: str, where: Path | str = MANIFEST) -> str:
    """Why manifest ``m`` cannot be the manifest of ``stage/key`` ("" if it can): it must name that stage and
    key, list its files as ``{relative path: {"size": int, "sha256": str}}`` and its parents as
    ``{stage: key}``."""
    if m.get("stage") != stage or m.get("key") != key:
        return f"{where} names {m.get('stage')!r}/{m.get('key')!r}, not {stage}/{key}"
    files = m.get("files")
    if not isinstance(files, dict) or not all(
        isinstance(rel, str) and isinstance(info, dict) and type(info.get("size")) is int
        and isinstance(info.get("sha256"), str)
        for rel, info in files.items()
    ):
        return f"{where} has no valid \"files\" table ({{path: {{size, sha256}}}})"
    parents = m.get("parents", {})
    if not isinstance(parents, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in parents.items()):
        return f"{where} has no valid \"parents\" table ({{stage: key}})"
    return ""


def key_problem(m: dict[str, Any], stage: str, key: str) -> str:
    """Why ``key`` is not the hash of the stage, code version, config and parents manifest ``m`` records
    ("" if it is, or if ``m`` records no code version and config): a manifest that names another stage's
    parent, or another config, is not the computation its folder's key names."""
    if "code_version" not in m or "config" not in m:
        return ""
    expected = artifact_key(stage, m["code_version"], m["config"], m.get("parents", {}))
    if expected == key:
        return ""
    return (f"key {key[:12]} is not the hash of the recorded stage, code version, config and parents "
            f"({expected[:12]}): the manifest was edited")


def missing_outputs(patterns: list[str] | tuple[str, ...], files: Any) -> list[str]:
    """The declared output patterns (``fnmatch``, relative to the artifact) that no file of ``files`` matches."""
    names = list(files)
    return [p for p in patterns if not any(fnmatch.fnmatchcase(f, p) for f in names)]


def inputs_problem(m: dict[str, Any], expected: dict[str, Any]) -> str:
    """Why manifest ``m`` does not record the inputs ``expected`` (the caller's parents, config and code
    version) that its key stands for ("" if it does): reuse then never serves an artifact whose manifest
    claims other parents or another config than the computation the caller asks for."""
    for name in ("parents", "config", "code_version"):
        if name in expected and canonical_json(m.get(name)) != canonical_json(expected[name]):
            return f"its manifest records other {name} than the computation its key names: the manifest was edited"
    if missing := missing_outputs(expected.get("outputs") or (), m.get("files") or {}):
        return f"it lacks the declared output(s) {', '.join(missing)}"
    return ""

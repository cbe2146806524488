"""How an artifact is named: canonical JSON, its digests, the artifact key and the digest of a file table.

``key = hash(stage name, stage code version, resolved stage config, parent keys)``: two computations with
the same key are the same computation, so the store reuses one for the other.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any


def canonical_json(obj: Any) -> str:
    """Stable JSON used for hashing: sorted keys, no whitespace, non-JSON values as str."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def digest(obj: Any, length: int = 64) -> str:
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()[:length]


def artifact_key(stage: str, code_version: str, config: dict[str, Any], parents: dict[str, str]) -> str:
    """key = hash(stage name, stage code version, resolved stage config, parent keys)."""
    return digest({"stage": stage, "code": code_version, "config": config, "parents": parents}, 32)


def files_digest(files: dict[str, Any]) -> str:
    """The content digest of a manifest's file table ({path: {size, sha256}}): what a child records of each
    parent (``parent_files``) and the run record of each stage, so an edit upstream breaks a recorded digest."""
    return digest({rel: [info.get("size"), info.get("sha256")] for rel, info in files.items()})

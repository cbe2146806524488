"""The identity of an artifact store: a random id written once into ``<root>/_store_id.json``.

A run that sends its stages to other machines (flows/dispatch.py) names the store it means by its root *and*
this id; a worker whose store (``$KEPT_ARTIFACTS``, or the root it was sent) holds another id, or none, is not
that store (another mount, a copy, a fresh folder the worker would fill on its own) and refuses to start,
instead of writing artifacts the trigger never sees. A copy of a store carries its id, so the id alone does
not prove a shared folder: the trigger also checks, after each stage, that its own store holds the artifact.

The file follows the store's rules (docs/contracts.md, "Security"): it is written once through an
exclusively created temporary file and a hard link, which never replaces an id another process wrote first
and never writes through a link planted at the name; it is read without following a link, and at most
``MAX_ID_BYTES``. No stage imports this module: it is in no artifact key.
"""

from __future__ import annotations

import errno
import json
import os
import re
import socket
import uuid
from datetime import datetime, timezone
from pathlib import Path

from kept_lib.engine.store_errors import StoreError, store_write_error
from kept_lib.engine.store_files import read_store_json, real_dir

STORE_ID_FILE = "_store_id.json"  # {"store_id": 32 hex digits, "created": ISO time, "host": where it was made}
MAX_ID_BYTES = 4096  # the file is ~100 bytes; anything larger is not ours
_ID = re.compile(r"[0-9a-f]{32}")


def read_store_id(root: Path | str) -> str | None:
    """The id of the store at ``root``, or None if it has none yet.

    Raises:
        StoreError: the id file is a link, not a regular file, too large, or not an id file (one line naming it).
    """
    path = Path(root) / STORE_ID_FILE
    try:
        data = read_store_json(path, max_bytes=MAX_ID_BYTES)
    except FileNotFoundError:
        return None
    except OSError as e:
        why = {errno.ELOOP: "a symlink", errno.EFBIG: f"over {MAX_ID_BYTES} bytes"}.get(e.errno, e.strerror or str(e))
        raise StoreError(f"{path}: cannot read the store's id ({why}); remove the file to let kept write a new one") from None
    except ValueError as e:
        raise StoreError(f"{path}: not a store id file ({e}); remove it to let kept write a new one") from None
    store_id = data.get("store_id") if isinstance(data, dict) else None
    if not isinstance(store_id, str) or not _ID.fullmatch(store_id):
        raise StoreError(f"{path}: field store_id is not 32 hex digits; remove the file to let kept write a new one")
    return store_id


def ensure_store_id(root: Path | str) -> str:
    """The store's id, written first if it has none (once: of two processes racing, both get the first id)."""
    root = Path(root)
    if (existing := read_store_id(root)) is not None:
        return existing
    real_dir(root)  # the root itself, created if missing (a link planted above it is the user's own choice)
    path = root / STORE_ID_FILE
    tmp = root / f".{STORE_ID_FILE}.{uuid.uuid4().hex[:8]}.tmp"
    body = json.dumps({"store_id": uuid.uuid4().hex, "created": datetime.now(timezone.utc).isoformat(),
                       "host": socket.gethostname()}) + "\n"
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(body)
            f.flush()
            os.fsync(f.fileno())
        try:
            os.link(tmp, path)  # never replaces what is there (an id written first, or a planted link)
        except FileExistsError:
            pass
    except OSError as e:
        raise store_write_error(root, e) from e
    finally:
        tmp.unlink(missing_ok=True)
    store_id = read_store_id(root)
    if store_id is None:  # removed between the link and the read: someone else is managing this folder
        raise StoreError(f"{path} vanished while kept wrote it")
    return store_id


def store_mismatch(root: Path | str, expected_id: str, named: str) -> str:
    """Why the store at ``root`` is not the store whose id is ``expected_id`` ("" if it is).

    Args:
        named: how ``root`` was chosen, for the message (``$KEPT_ARTIFACTS on this worker``).
    """
    try:
        found = read_store_id(root)
    except StoreError as e:
        return f"the artifact store {root} ({named}) cannot be checked: {e}"
    if found == expected_id:
        return ""
    has = f"holds store id {found[:12]}" if found else f"has no {STORE_ID_FILE}"
    return (f"the artifact store {root} ({named}) {has}, not {expected_id[:12]}, the store this run was started "
            f"on: point KEPT_ARTIFACTS on this worker at that shared store")

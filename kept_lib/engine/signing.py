"""Manifest signatures: an HMAC-SHA256 of each manifest under a per-user key kept outside the store.

A manifest's sha256 table proves its files are the ones it lists, but whoever can edit a file can edit the
table too. The signature closes that: it is computed over the whole manifest (file table included) with a
secret that never lives in the store (``$KEPT_SIGNING_KEY``, default ``~/.config/kept/signing.key``, created
on first use, mode 0600), so a manifest edited by anyone who lacks the key no longer matches its signature,
and ``kept verify`` says so. A team that shares a store shares the key file (point ``KEPT_SIGNING_KEY`` at
it); a store signed with another key verifies as "signed with another key", never as intact.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import os
import secrets
from pathlib import Path
from typing import Any

KEY_ENV = "KEPT_SIGNING_KEY"
KEY_BYTES = 32
SIGNATURE = "signature"  # the manifest field: {"key_id": first 16 hex of sha256(key), "hmac": hex}


def key_path() -> Path:
    return Path(os.environ.get(KEY_ENV) or Path.home() / ".config" / "kept" / "signing.key").expanduser()


def _canonical(manifest: dict[str, Any]) -> bytes:
    body = {k: v for k, v in manifest.items() if k != SIGNATURE}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), default=str).encode()


def key_id(key: bytes) -> str:
    return hashlib.sha256(key).hexdigest()[:16]


def signing_key(create: bool = True) -> bytes | None:
    """This user's key: read from ``key_path()``, created there first if missing and ``create``. None if it
    cannot be read or created (a read-only home): manifests are then written unsigned and verify says so."""
    path = key_path()
    try:
        return _read_key(path)
    except FileNotFoundError:
        if not create:
            return None
    except OSError:
        return None
    try:
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(secrets.token_bytes(KEY_BYTES))
            f.flush()
            os.fsync(f.fileno())
        try:
            os.link(tmp, path)  # never replaces a key another process created first
        except FileExistsError:
            pass
        finally:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        return _read_key(path)
    except OSError:
        return None


def _read_key(path: Path) -> bytes:
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    with os.fdopen(fd, "rb") as f:
        key = f.read(KEY_BYTES + 1)
    if len(key) != KEY_BYTES:
        raise OSError(f"{path} is not a {KEY_BYTES}-byte key")
    return key


def sign(manifest: dict[str, Any]) -> dict[str, str] | None:
    """The signature field for ``manifest`` (everything but its own signature), or None without a key."""
    key = signing_key()
    if key is None:
        return None
    return {"key_id": key_id(key), "hmac": hmac.new(key, _canonical(manifest), hashlib.sha256).hexdigest()}


def signature_problem(manifest: dict[str, Any]) -> str:
    """Why ``manifest`` is not signed by this user's key ("" if it is)."""
    sig = manifest.get(SIGNATURE)
    if not isinstance(sig, dict) or not isinstance(sig.get("hmac"), str):
        return "the manifest is not signed (written before signing existed, without a key, or by hand)"
    key = signing_key(create=False)
    if key is None:
        return f"the manifest cannot be checked: no signing key at {key_path()} (${KEY_ENV})"
    if sig.get("key_id") != key_id(key):
        return (f"the manifest is signed with another key (id {str(sig.get('key_id'))[:16]}, yours is {key_id(key)} "
                f"at {key_path()}): written by another user, or edited")
    expected = hmac.new(key, _canonical(manifest), hashlib.sha256).hexdigest()
    if not hmac.compare_digest(expected, sig["hmac"]):
        return "the manifest's signature does not match its content: the manifest was edited after it was written"
    return ""

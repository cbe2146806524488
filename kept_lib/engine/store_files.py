"""The store's folders and files on disk: their layout, and reading and writing them without ever following
a link planted in the store (a store may come from anyone).

Layout::

    <root>/<stage>/<key>/                 an artifact (its files and manifest.json)
    <root>/<stage>/.tmp/<key>-<rand>/     artifacts being written, old copies being removed
    <root>/<stage>/.damaged/<key>-<time>-<rand>/  damaged artifacts moved aside
    <root>/<stage>/.locks/<key>.lock      one flock per key
    <root>/_checkpoints/<stage>/<key>/    resumable training state
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import stat
import uuid
from pathlib import Path
from typing import Any

from kept_lib.engine.store_errors import StoreError, store_write_error

DAMAGED = ".damaged"  # <root>/<stage>/.damaged/<key>-<time>-<rand>/: damaged artifacts moved aside
TMP = ".tmp"  # <root>/<stage>/.tmp/<key>-<rand>/: artifacts being written, old copies being removed
LOCKS = ".locks"  # <root>/<stage>/.locks/<key>.lock: one flock per key
CHECKPOINTS = "_checkpoints"  # <root>/_checkpoints/<stage>/<key>/: resumable training state

MAX_STORE_JSON_BYTES = 64 * 2**20  # a manifest of 100k files is ~12 MB; anything larger is not one of ours


def artifact_path(root: Path, stage: str, key: str) -> Path:
    """``root/stage/key``; an address that would leave the store or name one of its own folders is refused."""
    if not stage or "/" in stage or stage.startswith(".") or not key or "/" in key or key.startswith("."):
        raise StoreError(f"invalid artifact address {stage!r}/{key!r}")
    return root / stage / key


def safe_relpath(base: Path, relative: str, resolved_base: Path | None = None) -> Path:
    """Resolve ``relative`` under ``base``; refuse anything that escapes it (path traversal).
    ``resolved_base``: ``base.resolve()`` if the caller already has it (a check of many files)."""
    if os.path.isabs(relative) or "\x00" in relative:
        raise StoreError(f"manifest of {base} lists an absolute or invalid path {relative!r}")
    p = (base / relative).resolve()
    b = resolved_base or base.resolve()
    if p != b and b not in p.parents:
        raise StoreError(f"manifest of {base} lists {relative!r}, which points outside the artifact")
    return p


def file_stat(base: Path, resolved_base: Path, relative: str, resolved_dirs: dict[str, bool]) -> os.stat_result | None:
    """``safe_relpath`` + stat for a check of many files, without resolving every path: the relative path
    is refused lexically (absolute, NUL, ``..``), each directory it lies in is resolved once
    (``resolved_dirs`` caches that), and the file itself is ``lstat``-ed; only a symlinked file takes the
    slow path. Returns the file's stat, or None if it is not a regular file there."""
    if os.path.isabs(relative) or "\x00" in relative:
        raise StoreError(f"manifest of {base} lists an absolute or invalid path {relative!r}")
    if ".." in relative.split("/"):
        raise StoreError(f"manifest of {base} lists {relative!r}, which points outside the artifact")
    parent = os.path.dirname(relative)
    inside = resolved_dirs.get(parent)
    if inside is None:
        d = (base / parent).resolve()
        inside = resolved_dirs[parent] = d == resolved_base or resolved_base in d.parents
    if not inside:
        raise StoreError(f"manifest of {base} lists {relative!r}, which points outside the artifact")
    try:
        st = os.lstat(os.path.join(resolved_base, relative))
    except OSError:
        return None
    if stat.S_ISLNK(st.st_mode):  # a link may point anywhere: resolve it the careful way
        p = safe_relpath(base, relative, resolved_base)
        try:
            st = os.stat(p)
        except OSError:
            return None
    return st if stat.S_ISREG(st.st_mode) else None


def symlinked_part(root: Path, *parts: str) -> Path | None:
    """The first of ``root/parts[0]``, ``root/parts[0]/parts[1]``, … that is a symlink, or None."""
    path = root
    for part in parts:
        path = path / part
        with contextlib.suppress(OSError):
            if stat.S_ISLNK(os.lstat(path).st_mode):
                return path
    return None


def fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON to ``path`` through a temporary file and an atomic rename.

    The temporary file is created exclusively and without following a link (a name planted in the folder
    cannot redirect the write), and the rename replaces a link at ``path`` rather than writing through it.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=2, sort_keys=True, default=str)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def real_dir(root: Path, *parts: str) -> Path:
    """``root/parts...``, each folder created if missing, refused if it is a symlink or not a folder.

    The store's own folders (``<stage>/``, ``.locks/``, ``.tmp/``, ``.damaged/``, ``_checkpoints/…``,
    ``_runs/``) are written through; a store may come from anyone, so a link planted in place of one of
    them must not redirect a write outside it (``lstat``: a link is never taken for the folder it names).
    """
    path = Path(root)
    try:
        path.mkdir(parents=True, exist_ok=True)
        for part in parts:
            path = path / part
            with contextlib.suppress(FileExistsError):
                os.mkdir(path)
            if not stat.S_ISDIR(os.lstat(path).st_mode):
                raise StoreError(f"{path} is a symlink or not a folder; kept does not write through it "
                                 f"(remove it to let the store recreate it)")
    except OSError as e:
        raise store_write_error(Path(root), e) from e
    return path


def open_store_file(path: Path) -> int:
    """A read-write fd on the regular file ``path`` (created if missing), never through a symlink: a link
    (dangling or not) or anything but a regular file there is refused with a StoreError."""
    try:
        fd = os.open(path, os.O_CREAT | os.O_RDWR | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK, 0o644)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise StoreError(f"{path} is a symlink; kept does not write through it (remove it)") from e
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise StoreError(f"{path} is not a regular file; kept does not write through it (remove it)")
    return fd


def read_store_json(path: Path, max_bytes: int = MAX_STORE_JSON_BYTES) -> Any:
    """A JSON file of the store (a manifest, a run record), read the careful way: never through a symlink,
    only a regular file (a FIFO or a device planted there would hang the reader), at most ``max_bytes``.
    Raises OSError (missing, unreadable, a link, too large) or ValueError (not UTF-8 JSON, nested too deep)."""
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise OSError(errno.EINVAL, "not a regular file", str(path))
        if st.st_size > max_bytes:
            raise OSError(errno.EFBIG, f"{st.st_size} bytes, over the {max_bytes // 2**20} MiB a store file may have",
                          str(path))
        raw = f.read(max_bytes + 1)
    try:
        return json.loads(raw.decode("utf-8"))
    except RecursionError:
        raise ValueError("JSON nested too deep") from None

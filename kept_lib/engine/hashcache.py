"""A per-user cache of verified file hashes: checking an artifact's files against its manifest costs a stat.

Reuse must not trust file sizes alone (two flipped bytes keep the size), but re-hashing every parent file
on every run would blow the cached-rerun budget. So a file's sha256 is computed once and remembered
together with the file's stat stamp (size, mtime_ns, ctime_ns, inode, device); while the stamp is unchanged
the remembered hash is used. Any write to the file changes its ctime (which no user can set back), so a
changed file always misses the cache and is hashed again. File times tick coarsely (a few ms), so a write
right after hashing could keep the stamp: as in git's "racy" index entries, a hash is only trusted if it was
taken at least ``RACY_NS`` after the file's last change; a file hashed sooner is hashed again next time.

The cache lives outside the store, in ``$KEPT_HASH_CACHE`` or ``$XDG_CACHE_HOME/kept/verified-sha256.sqlite``
(default ``~/.cache/kept/...``): a store someone sends cannot bring its own "already verified" claims, and a
read-only store still gets cached checks. If the cache cannot be opened, every check hashes (slower, never
wrong).
"""

from __future__ import annotations

import hashlib
import logging
import os
import sqlite3
import threading
import time
from pathlib import Path

log = logging.getLogger("kept.store")

CACHE_ENV = "KEPT_HASH_CACHE"
_HASH_CHUNK = 1 << 20

Stamp = tuple[int, int, int, int, int]
RACY_NS = 100_000_000  # 0.1 s: well above the coarse file-time tick (1-10 ms) of local filesystems


def sha256_file(path: Path | str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(_HASH_CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def stamp_of(st: os.stat_result) -> Stamp:
    """What identifies one version of a file's content: (size, mtime_ns, ctime_ns, inode, device)."""
    return (st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino, st.st_dev)


def default_cache_path() -> Path:
    if env := os.environ.get(CACHE_ENV):
        return Path(env).expanduser()
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "kept" / "verified-sha256.sqlite"


class HashCache:
    """sha256 of files by absolute path, valid while the file's stat stamp is unchanged (thread-safe)."""

    def __init__(self, path: Path | None = None):
        self.path = path or default_cache_path()
        self._conn: sqlite3.Connection | None = None
        self._unavailable = False
        self._lock = threading.Lock()

    def _db(self) -> sqlite3.Connection | None:
        if self._conn is None and not self._unavailable:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                conn = sqlite3.connect(self.path, timeout=10, check_same_thread=False, isolation_level=None)
                # WAL + synchronous=NORMAL: a commit does not fsync (about 25x faster: committing the dataset
                # artifact records 11k hashes), and the file stays consistent after a crash; losing the last
                # few records only means hashing those files again
                conn.execute("PRAGMA journal_mode=WAL")
                conn.execute("PRAGMA synchronous=NORMAL")
                conn.execute(
                    "CREATE TABLE IF NOT EXISTS verified (path TEXT PRIMARY KEY, size INTEGER, mtime_ns INTEGER, "
                    "ctime_ns INTEGER, ino INTEGER, dev INTEGER, sha256 TEXT, hashed_at_ns INTEGER)"
                )
                # one row per artifact folder whose every file was verified: the digest of all their stamps
                # and expected hashes, so an unchanged folder of 10k files costs 10k stats, not 10k lookups
                conn.execute("CREATE TABLE IF NOT EXISTS verified_folder (folder TEXT PRIMARY KEY, "
                             "signature TEXT, verified_at_ns INTEGER)")
                self._conn = conn
            except (OSError, sqlite3.Error) as e:
                log.debug("hash cache %s unavailable (%s); files are hashed on every check", self.path, e)
                self._unavailable = True
        return self._conn

    def _lookup(self, path: str, stamp: Stamp) -> str | None:
        with self._lock:
            db = self._db()
            if db is None:
                return None
            try:
                row = db.execute(
                    "SELECT size, mtime_ns, ctime_ns, ino, dev, sha256, hashed_at_ns FROM verified WHERE path = ?",
                    (path,),
                ).fetchone()
            except sqlite3.Error:
                return None
        if row is None or tuple(row[:5]) != stamp:
            return None
        last_change = max(stamp[1], stamp[2])
        return row[5] if row[6] - last_change >= RACY_NS else None  # a racy entry is not trusted

    def remember(self, path: Path | str, stamp: Stamp, sha256: str, hashed_at_ns: int) -> None:
        """Record that the file at ``path`` with ``stamp`` hashed to ``sha256`` when the clock read
        ``hashed_at_ns`` (``time.time_ns()`` taken before reading the file)."""
        with self._lock:
            db = self._db()
            if db is None:
                return
            try:
                db.execute("INSERT OR REPLACE INTO verified VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                           (str(path), *stamp, sha256, hashed_at_ns))
            except sqlite3.Error as e:  # locked for longer than the timeout, disk full, read-only home
                log.debug("hash cache %s not updated (%s)", self.path, e)

    def folder_verified(self, folder: str, signature: str, newest_change_ns: int) -> bool:
        """Whether ``folder`` was verified whole with exactly this ``signature`` (``folder_signature``), at
        least ``RACY_NS`` after its newest file change (the same racy rule as single files)."""
        with self._lock:
            db = self._db()
            if db is None:
                return False
            try:
                row = db.execute("SELECT signature, verified_at_ns FROM verified_folder WHERE folder = ?",
                                 (folder,)).fetchone()
            except sqlite3.Error:
                return False
        return row is not None and row[0] == signature and row[1] - newest_change_ns >= RACY_NS

    def remember_folder(self, folder: str, signature: str, verified_at_ns: int) -> None:
        """Record that every file of ``folder`` matched its manifest when the clock read ``verified_at_ns``
        (taken before the first file was read)."""
        with self._lock:
            db = self._db()
            if db is None:
                return
            try:
                db.execute("INSERT OR REPLACE INTO verified_folder VALUES (?, ?, ?)", (folder, signature, verified_at_ns))
            except sqlite3.Error as e:
                log.debug("hash cache %s not updated (%s)", self.path, e)

    def sha256(self, path: Path | str, trust_cache: bool = True) -> str:
        """The file's sha256: remembered if its stamp is unchanged (and ``trust_cache``), else hashed now."""
        path = os.path.abspath(path)
        before = stamp_of(os.stat(path))
        if trust_cache and (known := self._lookup(path, before)) is not None:
            return known
        started = time.time_ns()
        value = sha256_file(path)
        if stamp_of(os.stat(path)) == before:  # not written to while we read it
            self.remember(path, before, value, started)
        return value


def folder_signature(entries: list[tuple[str, Stamp, str]]) -> tuple[str, int]:
    """(digest, newest change in ns) of an artifact folder's files: each (relative path, stat stamp,
    sha256 the manifest expects). Any rewrite, replacement or manifest edit changes the digest."""
    h = hashlib.sha256()
    newest = 0
    for rel, stamp, expected in entries:
        h.update(f"{rel}\0{stamp}\0{expected}\n".encode())
        newest = max(newest, stamp[1], stamp[2])
    return h.hexdigest(), newest


_shared: dict[Path, HashCache] = {}
_shared_lock = threading.Lock()


def shared_cache() -> HashCache:
    """The process's cache for the current ``default_cache_path()``."""
    path = default_cache_path()
    with _shared_lock:
        if path not in _shared:
            _shared[path] = HashCache(path)
        return _shared[path]

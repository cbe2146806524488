"""A per-user cache of what the code version reads from each source file, keyed by the file's bytes.

Planning a run computes the code version of every stage (kept_lib.engine.codeversion): it parses some
130 first-party modules, walks their syntax trees for imports and hashes their docstring-free text. That
is ~1.7 s of a fully cached rerun's ~2 s, and it gives the same answer until a file's bytes change. So
each fact is remembered under the sha256 of the source bytes it was computed from: the normalised digest,
the modules a file imports (as module ``name``), and a stage function's slice (its text digest and the
modules it imports). A file whose bytes changed has another sha256 and misses; an entry can only ever be
read for the exact bytes it was made from, so the cache can make planning faster, never its keys other.

The cache lives outside the store, in ``$KEPT_CODE_CACHE`` or ``$XDG_CACHE_HOME/kept/code-digests-v1.json``
(default ``~/.cache/kept/...``), and is written atomically (a temporary file renamed over it: a symlink
planted at its name is replaced, never written through). A file that cannot be read, is over
``MAX_BYTES`` or holds anything but the expected shapes counts as empty; a cache that cannot be written
is skipped. Either way planning computes every fact itself: slower, never wrong.
"""

from __future__ import annotations

import json
import logging
import os
import re
import tempfile
import threading
from functools import lru_cache
from pathlib import Path

log = logging.getLogger("kept.plan")

CACHE_ENV = "KEPT_CODE_CACHE"
SCHEME = "ast-v1"  # the normalisation the digests were made with (codeversion.normalised_code)
MAX_BYTES = 8 << 20  # ~130 modules take ~60 KB; a file this large is not ours
MAX_SOURCES = 2048  # source versions kept: the oldest are dropped first when more accumulate

_HEX64 = re.compile(r"[0-9a-f]{64}")
_MODULE = re.compile(r"[A-Za-z_][A-Za-z0-9_.]{0,199}")


def default_cache_path() -> Path:
    if env := os.environ.get(CACHE_ENV):
        return Path(env).expanduser()
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "kept" / "code-digests-v1.json"


def _modules(value: object) -> list[str] | None:
    if isinstance(value, list) and all(isinstance(m, str) and _MODULE.fullmatch(m) for m in value):
        return value
    return None


class CodeDigestCache:
    """Facts about source files by the sha256 of their bytes (thread-safe; loaded on first use)."""

    def __init__(self, path: Path | None = None):
        self.path = path or default_cache_path()
        self._entries: dict[str, dict] | None = None
        self._dirty = False
        self._lock = threading.Lock()

    def _load(self) -> dict[str, dict]:
        if self._entries is None:
            self._entries = {}
            try:
                with open(self.path, "rb") as f:
                    raw = f.read(MAX_BYTES + 1)
                data = json.loads(raw) if len(raw) <= MAX_BYTES else None
            except (OSError, ValueError) as e:
                if not isinstance(e, FileNotFoundError):
                    log.debug("code digest cache %s unreadable (%s); ignored", self.path, e)
                data = None
            if isinstance(data, dict) and data.get("scheme") == SCHEME and isinstance(data.get("sources"), dict):
                self._entries = {k: v for k, v in data["sources"].items() if _HEX64.fullmatch(k) and isinstance(v, dict)}
        return self._entries

    def _entry(self, source_sha: str) -> dict:
        entries = self._load()
        return entries.setdefault(source_sha, {})

    def digest(self, source_sha: str) -> str | None:
        """The normalised digest of the source with these bytes, if known."""
        with self._lock:
            value = self._entry(source_sha).get("digest")
        return value if isinstance(value, str) and _HEX64.fullmatch(value) else None

    def remember_digest(self, source_sha: str, digest: str) -> None:
        with self._lock:
            self._entry(source_sha)["digest"] = digest
            self._dirty = True

    def imports(self, source_sha: str, module: str) -> list[str] | None:
        """The modules the source with these bytes imports when it is module ``module``, if known."""
        with self._lock:
            value = self._entry(source_sha).get("imports", {})
        return _modules(value.get(module)) if isinstance(value, dict) else None

    def remember_imports(self, source_sha: str, module: str, imported: list[str]) -> None:
        with self._lock:
            self._entry(source_sha).setdefault("imports", {})[module] = sorted(imported)
            self._dirty = True

    def function_slice(self, source_sha: str, entry: str) -> tuple[str, list[str]] | None:
        """(digest of the slice's text, modules the slice imports) of ``entry`` ("module:function"), if known."""
        with self._lock:
            value = self._entry(source_sha).get("slices", {})
        item = value.get(entry) if isinstance(value, dict) else None
        if isinstance(item, list) and len(item) == 2 and isinstance(item[0], str) and _HEX64.fullmatch(item[0]):
            imported = _modules(item[1])
            return (item[0], imported) if imported is not None else None
        return None

    def remember_function_slice(self, source_sha: str, entry: str, text_digest: str, imported: list[str]) -> None:
        with self._lock:
            self._entry(source_sha).setdefault("slices", {})[entry] = [text_digest, sorted(imported)]
            self._dirty = True

    def save(self) -> None:
        """Write the cache if anything was learnt (atomically; a failure only costs the next plan time)."""
        with self._lock:
            if not self._dirty or self._entries is None:
                return
            entries = {k: v for k, v in self._entries.items() if v}
            if len(entries) > MAX_SOURCES:
                entries = dict(list(entries.items())[-MAX_SOURCES:])
            text = json.dumps({"scheme": SCHEME, "sources": entries}, sort_keys=False, separators=(",", ":"))
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=".code-digests.", suffix=".tmp")
                try:
                    with os.fdopen(fd, "w", encoding="utf-8") as f:
                        f.write(text)
                    os.replace(tmp, self.path)  # replaces a link at the name; never writes through it
                except BaseException:
                    Path(tmp).unlink(missing_ok=True)
                    raise
                self._dirty = False
            except OSError as e:  # read-only home, disk full
                log.debug("code digest cache %s not written (%s)", self.path, e)


def shared_cache() -> CodeDigestCache:
    """The process's cache for the current ``default_cache_path()``."""
    return _cache_at(default_cache_path())


@lru_cache(maxsize=None)
def _cache_at(path: Path) -> CodeDigestCache:
    return CodeDigestCache(path)

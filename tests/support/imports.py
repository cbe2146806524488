"""Importing modules a test writes into a temporary folder, and forgetting them after."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from kept_lib.engine import codeversion


@contextmanager
def importable_from(folder: Path, monkeypatch) -> Iterator[Path]:
    """``folder`` on sys.path within the block; the modules imported from it are forgotten after (only those:
    a library module imported meanwhile stays, as re-importing it may not be safe). The code-version cache of
    package folders is cleared on both sides, since the same package names point elsewhere in each test."""
    monkeypatch.syspath_prepend(str(folder))
    codeversion._package_dir.cache_clear()
    try:
        yield folder
    finally:
        for name, module in list(sys.modules.items()):
            if str(getattr(module, "__file__", None) or "").startswith(str(folder)):
                del sys.modules[name]
        codeversion._package_dir.cache_clear()

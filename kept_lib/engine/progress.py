"""Progress reporting for long loops: a tqdm bar on a terminal, periodic log lines elsewhere."""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")


def track(
    iterable: Iterable[T],
    total: int | None = None,
    desc: str = "",
    enabled: bool = True,
    log: logging.Logger | None = None,
    every_s: float = 10.0,
) -> Iterator[T]:
    """Yield from ``iterable`` while reporting progress.

    On a TTY this is a tqdm bar; otherwise (Prefect logs, CI) one log line every ``every_s`` seconds,
    so a long stage never looks hung. ``enabled=False`` yields silently.
    """
    if total is None:
        try:
            total = len(iterable)  # type: ignore[arg-type]
        except TypeError:
            total = None
    if not enabled:
        yield from iterable
        return
    if sys.stderr.isatty():
        from tqdm.auto import tqdm

        yield from tqdm(iterable, total=total, desc=desc, leave=False)
        return
    log = log or logging.getLogger("kept")
    start = last = time.monotonic()
    n = 0
    for item in iterable:
        yield item
        n += 1
        now = time.monotonic()
        if now - last >= every_s:
            last = now
            rate = n / max(now - start, 1e-9)
            of = f"/{total}" if total else ""
            log.info("%s: %d%s (%.1f/s)", desc, n, of, rate)

"""Progress reporting for long loops: a tqdm bar on a terminal, plain periodic lines elsewhere.

Off a terminal (a pipe, a CI log, Prefect's workers) ``track`` logs one line every ``every_s`` seconds
(``encoder epoch 1/3: 40/120 (33%), 3.2/s, loss 1.9643, ETA 25 s``), so a long stage never looks hung and
the Prefect UI has the lines; a short loop prints nothing. The `kept` command's quiet console hides log
records below WARNING, so it asks for the same lines on stderr as well (``set_console_lines``): one
line per interval whether or not ``-v`` is given, never both.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import TypeVar

T = TypeVar("T")


@dataclass
class _ConsoleLines:
    """Whether ``track`` also writes its off-terminal lines to stderr (the CLI's quiet console)."""

    on: bool = False


_CONSOLE = _ConsoleLines()


def set_console_lines(on: bool) -> None:
    """Write each progress line to stderr too (``kept`` without ``-v``, whose console shows no INFO record)."""
    _CONSOLE.on = on


def eta_text(seconds: float) -> str:
    """``37 s``, ``4 min 05 s``, ``1 h 02 min``."""
    seconds = max(0, int(round(seconds)))
    if seconds < 60:
        return f"{seconds} s"
    if seconds < 3600:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"


def progress_line(desc: str, n: int, total: int | None, elapsed: float, status: str = "") -> str:
    """One progress line: count (of total, percent), rate, the loop's own status (a loss), ETA."""
    rate = n / max(elapsed, 1e-9)
    parts = [f"{desc}: {n}/{total} ({100 * n / total:.0f}%)" if total else f"{desc}: {n}", f"{rate:.1f}/s"]
    if status:
        parts.append(status)
    if total and n < total and rate > 0:
        parts.append(f"ETA {eta_text((total - n) / rate)}")
    return ", ".join(parts)


def track(
    iterable: Iterable[T],
    total: int | None = None,
    desc: str = "",
    enabled: bool = True,
    log: logging.Logger | None = None,
    every_s: float = 10.0,
    status: Callable[[], str] | None = None,
) -> Iterator[T]:
    """Yield from ``iterable`` while reporting progress.

    On a TTY this is a tqdm bar; otherwise one line every ``every_s`` seconds (``progress_line``) to ``log``
    and, under ``set_console_lines(True)``, to stderr. ``status()`` (e.g. ``"loss 1.96"``) is shown beside
    the count, evaluated only when a line is drawn. ``enabled=False`` yields silently.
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

        bar = tqdm(iterable, total=total, desc=desc, leave=False)
        drawn = time.monotonic()
        for item in bar:
            yield item
            if status is not None and time.monotonic() - drawn >= 1.0:  # tqdm redraws a few times a second
                drawn = time.monotonic()
                bar.set_postfix_str(status(), refresh=False)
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
            line = progress_line(desc, n, total, now - start, status() if status is not None else "")
            log.info("%s", line)
            if _CONSOLE.on:
                sys.stderr.write(f"  {line}\n")
                sys.stderr.flush()

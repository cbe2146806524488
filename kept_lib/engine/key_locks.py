"""One lock per artifact key, and the signal handling that ends a wait for one.

A per-key lock file (``<root>/<stage>/.locks/<key>.lock``, an ``flock``) serialises two processes that
compute the same key: the second one says once who holds it and since when, waits, and then reuses the
first one's result. The wait polls, so SIGINT / SIGTERM (``interrupt_lock_waits_on_signals``) or the main
thread stopping ends it with ``LockWaitInterrupted``.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from kept_lib.engine.manifest import utcnow
from kept_lib.engine.store_errors import StoreError, store_write_error
from kept_lib.engine.store_files import LOCKS, open_store_file, real_dir

log = logging.getLogger("kept.store")

LOCK_POLL_S = 0.2  # how often a process waiting for another one's key lock looks again


class LockWaitInterrupted(StoreError):
    """The process is shutting down (SIGINT / SIGTERM) while waiting for another process's key lock."""


@contextlib.contextmanager
def key_lock(root: Path, stage: str, key: str) -> Iterator[None]:
    """Hold the lock of ``stage/key`` in the store at ``root``; while another process holds it, say so once
    and wait (interruptibly)."""
    lock_path = real_dir(root, stage, LOCKS) / f"{key}.lock"
    try:
        fd = open_store_file(lock_path)
    except OSError as e:
        raise store_write_error(root, e) from e
    try:
        _wait_for_lock(fd, f"{stage}/{key[:12]}")
        _write_holder(fd)
        try:
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def _write_holder(fd: int) -> None:
    """Record who holds the lock (read by a process that has to wait for it)."""
    holder = {"pid": os.getpid(), "host": socket.gethostname(), "since": utcnow()[:19] + "Z"}
    with contextlib.suppress(OSError):
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(holder).encode(), 0)


def _describe_holder(fd: int) -> str:
    try:
        holder = json.loads(os.pread(fd, 4096, 0) or b"{}")
        return f"held by pid {holder['pid']} on {holder['host']} since {holder['since']}"
    except (OSError, ValueError, TypeError, KeyError):
        return "held by another process"


_stop_waiting = threading.Event()


def stop_lock_waits() -> None:
    """Make every wait for another process's key lock in this process end (with ``LockWaitInterrupted``)."""
    _stop_waiting.set()


def interrupt_lock_waits_on_signals() -> None:
    """SIGINT and SIGTERM end lock waits in every thread, then act as before (KeyboardInterrupt; SIGTERM's
    previous handler, by default: terminate). Call from the main thread (the ``kept`` CLI does)."""

    def handler(signum, frame):
        stop_lock_waits()
        previous = previous_handlers[signum]
        if callable(previous):
            return previous(signum, frame)
        signal.signal(signum, previous if previous is not None else signal.SIG_DFL)
        os.kill(os.getpid(), signum)  # SIG_DFL: terminate as if we had not been here (flocks are released)
        return None

    handler.stops_lock_waits = True  # type: ignore[attr-defined]
    previous_handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig, previous in previous_handlers.items():
        if not getattr(previous, "stops_lock_waits", False):  # installed once per process
            signal.signal(sig, handler)
    _watch_signals_through_wakeup_fd()


_wakeup_watched = False


def _watch_signals_through_wakeup_fd() -> None:
    """Also end lock waits when SIGINT / SIGTERM arrive while someone else's handler is installed: Prefect
    swaps in its own SIGTERM handler during a flow run and calls the previous one only after its crash
    handling, which waits for the task thread that is waiting for the lock. The interpreter writes every
    signal's number to the wakeup fd whatever the Python handler, so a daemon thread reading it sees them."""
    global _wakeup_watched
    if _wakeup_watched:
        return
    try:
        read_end, write_end = os.pipe()
        os.set_blocking(write_end, False)
        previous = signal.set_wakeup_fd(write_end, warn_on_full_buffer=False)
    except (ValueError, OSError):  # not the main thread
        return
    if previous != -1:  # an event loop uses it: leave it to that loop
        signal.set_wakeup_fd(previous)
        os.close(read_end)
        os.close(write_end)
        return
    _wakeup_watched = True

    def watch() -> None:
        while data := os.read(read_end, 64):
            if signal.SIGINT in data or signal.SIGTERM in data:
                stop_lock_waits()

    threading.Thread(target=watch, name="kept-lock-wait-signals", daemon=True).start()


def _shutting_down() -> bool:
    """True once SIGINT / SIGTERM reached the process (``interrupt_lock_waits_on_signals``) or the main thread
    has stopped (the interpreter is joining worker threads): a stage waiting for a lock must then end."""
    return _stop_waiting.is_set() or not threading.main_thread().is_alive()


def _wait_for_lock(fd: int, what: str) -> None:
    """Take the lock on ``fd``; if another process holds it, log once who and since when, then poll.

    Polling (not a blocking flock) keeps the wait interruptible: in the main thread a signal's exception
    arrives in ``time.sleep``; in a worker thread the loop sees the main thread stop and raises.
    """
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return
    except BlockingIOError:
        pass
    log.warning("waiting for %s, %s", what, _describe_holder(fd))
    while True:
        if _shutting_down():
            raise LockWaitInterrupted(f"stopped waiting for {what}: the process is shutting down")
        time.sleep(LOCK_POLL_S)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            continue

"""No process outlives a `kept` run, however it ends (kill -9 included).

A run starts processes it does not always get to stop: Prefect's temporary API server (a uvicorn
subprocess), the dataset stage's process pool and its resource tracker, Dask workers. When `kept` is killed
with SIGKILL none of its own clean-up runs, and those children live on (a ~235 MB server each). The
kernel's parent-death signal is per process and is not inherited, so it cannot be set on children that
libraries start. Instead `kept run` starts this small watcher first (``python -m flows.reaper PID``): it
asks the kernel for a signal when `kept` dies (``PR_SET_PDEATHSIG``), keeps a list of `kept`'s descendants
(pid and start time, from /proc, twice a second), and when `kept` is gone sends them SIGTERM, then SIGKILL to
any still alive after a grace period. A descendant that started a session of its own (a daemon: ``setsid``)
is left alone. Linux only; elsewhere the watcher is not started.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

PR_SET_PDEATHSIG = 1
SCAN_INTERVAL_S = 0.5
TERM_GRACE_S = 3.0


def start_reaper() -> subprocess.Popen | None:
    """Start the watcher of this process (None where /proc or prctl are missing)."""
    if not sys.platform.startswith("linux") or not Path("/proc/self/stat").exists():
        return None
    return subprocess.Popen([sys.executable, "-m", "flows.reaper", str(os.getpid())], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, close_fds=True)


def _stat(pid: int) -> tuple[int, int, int] | None:
    """(ppid, session id, start time) of ``pid`` from /proc, or None if it is gone or a zombie."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_bytes()
    except OSError:
        return None
    fields = raw[raw.rindex(b")") + 2:].split()  # after "pid (comm) ": state ppid pgrp session ...
    if fields[0] in (b"Z", b"X"):
        return None
    return int(fields[1]), int(fields[3]), int(fields[19])


def _processes() -> dict[int, tuple[int, int, int]]:
    out = {}
    for entry in os.scandir("/proc"):
        if entry.name.isdigit() and (st := _stat(int(entry.name))) is not None:
            out[int(entry.name)] = st
    return out


def descendants(roots: set[int], table: dict[int, tuple[int, int, int]]) -> set[int]:
    """Every process in ``table`` below one of ``roots`` (roots excluded)."""
    children: dict[int, list[int]] = {}
    for pid, (ppid, _, _) in table.items():
        children.setdefault(ppid, []).append(pid)
    found, stack = set(), list(roots)
    while stack:
        for child in children.get(stack.pop(), []):
            if child not in found:
                found.add(child)
                stack.append(child)
    return found - roots


def watch(parent: int) -> None:
    """Follow ``parent``'s descendants until it dies, then end those that are left."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    parent_gone = False

    def on_parent_death(signum, frame):
        nonlocal parent_gone
        parent_gone = True

    signal.signal(signal.SIGTERM, on_parent_death)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C is kept's to handle; we act once it is gone
    me = os.getpid()
    session = os.getsid(parent) if _stat(parent) else os.getsid(0)
    known: dict[int, int] = {}  # pid -> start time (a pid reused by an unrelated process is never touched)
    while not parent_gone and os.getppid() == parent:
        table = _processes()
        for pid in descendants({parent}, table) - {me}:
            if table[pid][1] == session:
                known[pid] = table[pid][2]
        time.sleep(SCAN_INTERVAL_S)
    # The parent is gone: its children were re-parented, but their own children still hang below them.
    table = _processes()
    alive = {pid for pid, start in known.items() if pid in table and table[pid][2] == start}
    alive |= {pid for pid in descendants(alive, table) if table[pid][1] == session}
    alive.discard(me)
    _end(alive)


def _end(pids: set[int]) -> None:
    starts = {pid: st[2] for pid in pids if (st := _stat(pid)) is not None}
    for pid in starts:
        _signal(pid, signal.SIGTERM)
    deadline = time.monotonic() + TERM_GRACE_S
    while time.monotonic() < deadline and any(_same(pid, start) for pid, start in starts.items()):
        time.sleep(0.1)
    for pid, start in starts.items():
        if _same(pid, start):
            _signal(pid, signal.SIGKILL)


def _same(pid: int, start: int) -> bool:
    """Whether ``pid`` is still the live process that started at ``start``."""
    st = _stat(pid)
    return st is not None and st[2] == start


def _signal(pid: int, signum: int) -> None:
    try:
        os.kill(pid, signum)
    except (ProcessLookupError, PermissionError):
        pass


if __name__ == "__main__":
    watch(int(sys.argv[1]))

"""The warm process beside `kept server`: a `kept run` that does not import Prefect again.

Importing Prefect takes 1.4-1.9 s of every `kept run` on 2 cores: most of a one-stage recompute once a server
runs (issue 37's target for that recompute is 2 s). While `kept server` runs, the first `kept run` (or `kept
ablate`) that goes through Prefect starts this process (``python -m flows.warm_process HOME``, in a session of
its own, so the run's reaper leaves it alone) and runs on as it would have. The warm process imports Prefect
once, under that run's Prefect settings, and waits on a Unix socket in the server's home (mode 0600, and it
serves only its own user). A later run or ablation whose Prefect settings are the same sends it its command
line, working directory, environment, umask, ``sys.path`` and its standard streams (the descriptors
themselves); the warm process forks, and the child runs the command as its own process would have: it is
the command's process from there on, with its reaper, its exit handlers (Prefect's included) and its exit
status. Of this project's packages the warm process imports only this module, flows/warm_client.py (the
command's side) and flows/server.py (whether its server still runs), and a child drops them: it imports every
module of them from disk, so an edited stage runs as edited, under the key its code gives.

The command's own process forwards the signals it gets (Ctrl-C, SIGTERM, SIGHUP, SIGQUIT) to the child and
exits with the child's status (128 + N for signal N, as a shell reports it). If that process dies (kill -9),
the child is sent SIGTERM, then SIGKILL ``TERM_GRACE_S`` later. Job control is not forwarded: Ctrl-Z stops
the command's own process, and the command runs on until that process is continued.

A run does not use it, and imports Prefect itself as it would without it, when anything read at import could
differ: an environment variable ``PREFECT_*``, ``PYTHON*``, ``DO_NOT_TRACK`` or of the locale, the interpreter
or its flags, or where ``prefect`` would be imported from; or when a file of any module it imported has
changed since (an upgrade, an edit of this file): it then exits, and the next run starts a fresh one. It exits
too when the Prefect server it was started for stops, and after ``IDLE_EXIT_S`` without a request. `kept
server stop` stops it (after the commands it runs have finished).
"""

from __future__ import annotations

import fcntl
import importlib
import json
import os
import selectors
import signal
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from flows.server import server_pid
from flows.warm_client import (CHILD_ENV, FORWARDED_SIGNALS, INFO_NAME, LOCK_NAME, SOCKET_NAME, TERM_GRACE_S, identity,
                               send_message)

#: Imported once, before any fork (each is imported by every run through Prefect; none imports numpy or torch).
PRELOAD = ("prefect", "prefect.main", "prefect.flow_engine", "prefect.task_engine", "prefect.artifacts",
           "prefect.client.orchestration", "prefect.concurrency.sync", "prefect.context", "yaml", "pydantic")
#: This project's packages: the warm process's own modules of them are dropped in a child, which imports them afresh.
OWN_PACKAGES = ("flows", "kept_lib", "tasks")
MAX_REQUEST_BYTES = 4 << 20
REQUEST_TIMEOUT_S = 10.0  # to read a command
IDLE_EXIT_S = 8 * 3600.0
POLL_S = 2.0


def _differences(a: dict, b: dict) -> list[str]:
    diffs = [k for k in a if k != "env" and a[k] != b.get(k)]
    env_a, env_b = a["env"], b.get("env", {})
    diffs += [f"${k}" for k in sorted(set(env_a) | set(env_b)) if env_a.get(k) != env_b.get(k)]
    return diffs


# ---------------------------------------------------------------------------------------------------------
# The warm process


@dataclass
class Command:
    """A command the warm process runs, as the child that runs it sees it."""

    request: dict
    fds: list[int]


@dataclass
class Running:
    """A child running a command, the connection to the command's process, and when to SIGKILL it."""

    conn: socket.socket
    pidfd: int
    client_gone: bool = False
    kill_at: float | None = None


@dataclass
class WarmProcess:
    """The warm process's state: its socket, what it must match to serve, and the commands it runs."""

    home: Path
    listener: socket.socket
    selector: selectors.BaseSelector
    identity: dict
    files: dict[str, tuple[int, int]]
    running: dict[int, Running] = field(default_factory=dict)
    stopping: bool = False
    last_request: float = field(default_factory=time.monotonic)

    def log(self, text: str) -> None:
        print(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} pid {os.getpid()}: {text}", flush=True)

    def stale(self) -> str | None:
        """The first imported file that changed since the preload, if any."""
        for path, (mtime, size) in self.files.items():
            try:
                st = os.stat(path)
            except OSError:
                return path
            if (st.st_mtime_ns, st.st_size) != (mtime, size):
                return path
        return None

    def server_gone(self) -> bool:
        """The Prefect server of this home has stopped."""
        return server_pid(self.home) is None

    def next_command(self) -> tuple[socket.socket, Command] | None:
        """Wait for something to do; a command to fork for, or None (a child ended, a signal came, ...)."""
        now = time.monotonic()
        for pid, child in self.running.items():
            if child.kill_at is not None and now >= child.kill_at:
                _signal_child(child.pidfd, signal.SIGKILL)
                child.kill_at = None
        for key, _ in self.selector.select(POLL_S):
            kind, pid = key.data
            if kind != "accept" and pid not in self.running:  # reaped by an earlier event of this round
                continue
            if kind == "accept":
                try:
                    conn, _ = self.listener.accept()
                except OSError:
                    continue
                if (command := self.receive(conn)) is not None:
                    return conn, command
            elif kind == "client":
                self.from_client(pid)
            elif kind == "exit":
                self.reap(pid)
        return None

    def receive(self, conn: socket.socket) -> Command | None:
        self.last_request = time.monotonic()
        fds: list[int] = []
        try:
            uid = struct.unpack("3i", conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i")))[1]
            if uid != os.getuid():
                raise PermissionError(f"a request from uid {uid}")
            conn.settimeout(REQUEST_TIMEOUT_S)
            data = b""
            while not data.endswith(b"\n"):
                chunk, got, _, _ = socket.recv_fds(conn, 1 << 16, 3)
                fds += got
                if not chunk or len(data) + len(chunk) > MAX_REQUEST_BYTES:
                    raise ValueError("a request cut short or over the size limit")
                data += chunk
            request = json.loads(data)
            if len(fds) != 3 or not isinstance(request, dict):
                raise ValueError("a request without its three streams")
        except (OSError, ValueError) as e:
            self.log(f"refused: {e}")
            for fd in fds:
                os.close(fd)
            conn.close()
            return None
        why, exiting = None, False
        if differences := _differences(self.identity, request.get("identity") or {}):
            why = "other settings: " + ", ".join(differences[:8])
        elif changed := self.stale():
            why, exiting = f"stale: {changed} changed since it was imported", True
        elif self.stopping or self.server_gone():
            why, exiting = "stopping", True
        if why:
            self.log(f"not serving {request.get('argv', [])[1:3]}: {why}")
            send_message(conn, {"ok": False, "why": why, "exiting": exiting, "pid": os.getpid()})
            for fd in fds:
                os.close(fd)
            conn.close()
            if exiting:
                self.stop_listening()
            return None
        return Command(request, fds)

    def started(self, pid: int, conn: socket.socket, command: Command) -> None:
        for fd in command.fds:
            os.close(fd)
        pidfd = os.pidfd_open(pid)
        self.running[pid] = Running(conn, pidfd)
        conn.settimeout(None)
        self.selector.register(conn, selectors.EVENT_READ, ("client", pid))
        self.selector.register(pidfd, selectors.EVENT_READ, ("exit", pid))
        send_message(conn, {"ok": True, "pid": pid})
        self.log(f"running {command.request['argv'][1:3]} as pid {pid}")

    def from_client(self, pid: int) -> None:
        child = self.running[pid]
        try:
            data = child.conn.recv(1 << 12)
        except OSError:
            data = b""
        if not data:  # the command's process is gone: so is its command
            child.client_gone = True
            self.selector.unregister(child.conn)
            _signal_child(child.pidfd, signal.SIGTERM)
            child.kill_at = time.monotonic() + TERM_GRACE_S
            return
        for line in data.splitlines():
            try:
                signum = int(json.loads(line)["signal"])
            except (ValueError, KeyError, TypeError):
                continue
            if signum in FORWARDED_SIGNALS:
                _signal_child(child.pidfd, signum)

    def reap(self, pid: int) -> None:
        child = self.running.pop(pid)
        _, status = os.waitpid(pid, 0)
        code = os.waitstatus_to_exitcode(status)
        self.selector.unregister(child.pidfd)
        os.close(child.pidfd)
        if not child.client_gone:
            send_message(child.conn, {"exit": code})
            self.selector.unregister(child.conn)
        child.conn.close()
        self.log(f"pid {pid} exited {code}")

    def stop_listening(self) -> None:
        """Take no more commands (a run then starts a fresh warm process, or imports Prefect itself); the
        running ones finish."""
        if not self.stopping:
            self.stopping = True
            self.selector.unregister(self.listener)
            self.listener.close()
            (self.home / SOCKET_NAME).unlink(missing_ok=True)
            (self.home / INFO_NAME).unlink(missing_ok=True)

    def done(self) -> bool:
        if not self.stopping and (time.monotonic() - self.last_request > IDLE_EXIT_S or self.server_gone()):
            self.stop_listening()
        return self.stopping and not self.running

    def in_child(self, conn: socket.socket) -> None:
        """In the forked child: the signal dispositions a fresh interpreter starts with (before a SIGTERM could
        reach the warm process's own handler), and none of the warm process's descriptors."""
        for s in (signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT, signal.SIGCHLD):
            signal.signal(s, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGPIPE, signal.SIG_IGN)
        for child in self.running.values():
            child.conn.close()
            os.close(child.pidfd)
        self.selector.close()
        if not self.stopping:
            self.listener.close()
        conn.close()


def _signal_child(pidfd: int, signum: int) -> None:
    try:
        signal.pidfd_send_signal(pidfd, signum)
    except OSError:
        pass


def serve(home: Path) -> Command | None:
    """The warm process's loop. Returns in a forked child only, with the command that child runs."""
    lock = os.open(home / LOCK_NAME, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o600)
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return None  # another warm process serves this home
    for name in PRELOAD:
        importlib.import_module(name)
    if threading.active_count() != 1:  # a fork would copy no thread but this one, and the locks they hold
        print(f"not serving: importing Prefect left {threading.active_count()} threads", flush=True)
        return None
    files = {}
    for module in list(sys.modules.values()):
        path = getattr(module, "__file__", None)
        if path and os.path.isfile(path):
            st = os.stat(path)
            files[path] = (st.st_mtime_ns, st.st_size)
    prefect = sys.modules["prefect"]
    sock_path = home / SOCKET_NAME
    sock_path.unlink(missing_ok=True)
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    mask = os.umask(0o177)
    try:
        listener.bind(str(sock_path))
    finally:
        os.umask(mask)
    listener.listen(16)
    selector = selectors.DefaultSelector()
    selector.register(listener, selectors.EVENT_READ, ("accept", 0))
    warm = WarmProcess(home, listener, selector, identity(dict(os.environ), prefect.__file__), files)

    def stop(signum, frame) -> None:
        warm.stop_listening()

    signal.signal(signal.SIGTERM, stop)
    tmp = home / f".{INFO_NAME}.{os.getpid()}"
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump({"pid": os.getpid(), "started": time.time()}, f)
    os.replace(tmp, home / INFO_NAME)
    warm.log(f"serving on {sock_path} (Prefect {prefect.__version__}, {len(files)} files watched)")
    try:
        while not warm.done():
            got = warm.next_command()
            if got is None:
                continue
            conn, command = got
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                warm.in_child(conn)
                os.close(lock)
                return command
            warm.started(pid, conn, command)
    finally:
        if os.getpid() == warm_pid and not warm.stopping:  # the loop failed
            sock_path.unlink(missing_ok=True)
            (home / INFO_NAME).unlink(missing_ok=True)
    if os.getpid() == warm_pid:
        warm.log("stopped")
    return None


def run_command(command: Command) -> int:
    """In the child: become the command's process, then run `kept` with its command line."""
    request = command.request
    for fd, own in zip(command.fds, (0, 1, 2)):
        os.dup2(fd, own)
        os.close(fd)
    os.setsid()  # no longer in the warm process's session: a signal to it is not one to this command
    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update({str(k): str(v) for k, v in request["env"].items()})
    os.environ[CHILD_ENV] = "1"
    os.umask(int(request["umask"]))
    time.tzset()
    sys.argv = [str(a) for a in request["argv"]]
    sys.path[:] = [str(p) for p in request["path"]]
    for name in list(sys.modules):
        if name.split(".")[0] in OWN_PACKAGES:
            del sys.modules[name]
    importlib.invalidate_caches()
    stdin, stdout, stderr = request["streams"]
    sys.stdin = sys.__stdin__ = open(0, encoding=stdin.get("encoding"), errors=stdin.get("errors"), closefd=False)
    # stdout and stderr stay the objects they are (Prefect's console handlers hold them), on the new descriptors
    for stream, options, fd in ((sys.stdout, stdout, 1), (sys.stderr, stderr, 2)):
        stream.reconfigure(line_buffering=True if fd == 2 else os.isatty(fd))
        if options.get("encoding") and (options["encoding"], options.get("errors")) != (stream.encoding, stream.errors):
            try:
                stream.reconfigure(encoding=options["encoding"], errors=options.get("errors"))
            except (OSError, LookupError, ValueError):
                pass  # a descriptor unlike the warm process's own (it asks where it stands): its encoding stays
    from flows.cli import main

    return main()


warm_pid = os.getpid()

if __name__ == "__main__":
    home_arg, wait_for = Path(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) > 2 else 0
    deadline = time.monotonic() + 30
    while wait_for and time.monotonic() < deadline:  # the stale one is finishing its commands
        try:
            os.kill(wait_for, 0)
        except OSError:
            break
        time.sleep(0.2)
    if (command := serve(home_arg)) is not None:
        sys.exit(run_command(command))

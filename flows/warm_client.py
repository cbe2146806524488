"""The command's side of the warm process (flows/warm_process.py, whose docstring says what it is): send this
process's command there, forward its signals, and exit with its status; start and stop it.

Imports nothing but the standard library, so that a command that goes there pays for no import of its own.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

SOCKET_NAME = "kept-warm.sock"
INFO_NAME = "kept-warm.json"  # {"pid": ..., "started": ...}
LOCK_NAME = "kept-warm.lock"  # held by the one warm process of a server home
LOG_NAME = "kept-warm.log"  # one line per request: what it ran or why it did not
#: Set in the child's environment: its `kept` runs the command itself instead of sending it here again.
CHILD_ENV = "KEPT_IN_WARM_PROCESS"
#: What Prefect and the interpreter read at import: a run whose values differ is not served.
IDENTITY_PREFIXES = ("PREFECT_", "PYTHON", "LC_")
IDENTITY_NAMES = ("DO_NOT_TRACK", "LANG", "LANGUAGE", "TZ")
REPLY_TIMEOUT_S = 10.0  # for the warm process's reply to a command
CONNECT_TIMEOUT_S = 2.0
TERM_GRACE_S = 3.0
FORWARDED_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)


def identity(env: dict[str, str], prefect_origin: str | None) -> dict:
    """What a run and the warm process must share for the child to behave as the run's own process."""
    return {
        "executable": sys.executable,
        "version": sys.version,
        "flags": list(sys.flags),
        "warnoptions": list(sys.warnoptions),
        "xoptions": sorted(map(str, sys._xoptions.items())),
        "prefect": prefect_origin,
        "env": {k: v for k, v in sorted(env.items()) if k.startswith(IDENTITY_PREFIXES) or k in IDENTITY_NAMES},
    }


def run_in_warm_process(home: Path) -> int | None:
    """Run this process's command (``sys.argv``) in the warm process of ``home``: its exit status, or None if
    the warm process is not there or does not serve this run (the caller then runs the command itself; a warm
    process is started for the next run where none is running)."""
    path = home / SOCKET_NAME
    conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        conn.settimeout(CONNECT_TIMEOUT_S)
        conn.connect(str(path))
    except OSError:
        conn.close()
        start_warm_process(home)
        return None
    with conn:
        request = {
            "identity": identity(dict(os.environ), _prefect_origin()),
            "argv": sys.argv, "cwd": os.getcwd(), "env": dict(os.environ), "path": sys.path,
            "umask": _umask(), "streams": [_stream_options(s) for s in (sys.stdin, sys.stdout, sys.stderr)],
        }
        fds = [_usable_fd(fd) for fd in (0, 1, 2)]
        try:
            socket.send_fds(conn, [json.dumps(request).encode() + b"\n"], fds)
            conn.settimeout(REPLY_TIMEOUT_S)
            reader = conn.makefile("rb")
            reply = json.loads(reader.readline() or b"{}")
        except (OSError, ValueError):
            return None
        finally:
            for fd, own in zip(fds, (0, 1, 2)):
                if fd != own:
                    os.close(fd)
        if not reply.get("ok"):
            if reply.get("exiting"):  # stale: the next run gets a fresh one
                start_warm_process(home, wait_for_exit_of=reply.get("pid"))
            return None
        conn.settimeout(None)
        previous = {s: signal.signal(s, lambda signum, _: send_message(conn, {"signal": signum})) for s in FORWARDED_SIGNALS}
        try:
            while True:
                try:
                    line = reader.readline()
                except InterruptedError:
                    continue
                if not line:
                    print("kept: the warm process ended before the command did; its status is unknown",
                          file=sys.stderr)
                    return 1
                message = json.loads(line)
                if "exit" in message:
                    code = int(message["exit"])
                    return code if code >= 0 else 128 - code
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)


def send_message(conn: socket.socket, message: dict) -> None:
    """One JSON line; a peer that is gone is not an error (its end is noticed where it is read)."""
    try:
        conn.sendall(json.dumps(message).encode() + b"\n")
    except OSError:
        pass


def _prefect_origin() -> str | None:
    try:
        spec = importlib.util.find_spec("prefect")
    except (ImportError, ValueError):
        return None
    return spec.origin if spec is not None else None


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _stream_options(stream) -> dict:
    return {"encoding": getattr(stream, "encoding", None), "errors": getattr(stream, "errors", None)}


def _usable_fd(fd: int) -> int:
    """``fd`` if it is open, else a descriptor of /dev/null (a command started with a standard stream closed)."""
    try:
        os.fstat(fd)
        return fd
    except OSError:
        return os.open(os.devnull, os.O_RDWR)


def start_warm_process(home: Path, wait_for_exit_of: int | None = None) -> None:
    """Start the warm process of ``home`` in the background, with this process's environment (its Prefect
    settings are the ones it will serve); one that is already running keeps its lock and the new one exits."""
    if len(str(home / SOCKET_NAME)) >= 100 or not hasattr(os, "pidfd_open"):  # AF_UNIX paths: 107 bytes; Linux 5.3+
        return
    if not home.is_dir():
        return
    try:  # never through a link someone left at the log's name
        log = os.open(home / LOG_NAME, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW, 0o600)
    except OSError:
        return
    try:
        subprocess.Popen([sys.executable, "-m", "flows.warm_process", str(home.resolve()), str(wait_for_exit_of or 0)],
                         stdin=subprocess.DEVNULL, stdout=log, stderr=log, close_fds=True,
                         start_new_session=True, env={**os.environ, CHILD_ENV: ""})
    finally:
        os.close(log)


def stop_warm_process(home: Path) -> bool:
    """Ask the warm process of ``home`` to stop (it finishes the commands it runs first); False if none ran."""
    if (pid := warm_process_pid(home)) is None:
        return False
    try:
        os.kill(pid, signal.SIGTERM)
    except OSError:
        return False
    return True


def warm_process_pid(home: Path) -> int | None:
    """The pid of the warm process of ``home`` if it runs: the pid its info file names, if that process is
    this interpreter running flows.warm_process for this home (a pid file can outlive its process)."""
    try:
        with open(home / INFO_NAME, "rb") as f:
            pid = int(json.loads(f.read(4096))["pid"])
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return pid if cmdline[1:4] == [b"-m", b"flows.warm_process", os.fsencode(home.resolve())] else None

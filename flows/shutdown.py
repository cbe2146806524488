"""A `kept` process ends soon after its command does, whatever Prefect's shutdown waits on.

After a flow crashes (SIGTERM, Ctrl-C, a failing stage), Python's exit first joins every non-daemon
thread and then runs Prefect's exit handlers, which drain logs and events to the API and stop the
temporary server. Any of them can wait forever: a thread still blocked on a store lock, or an events
client retrying its websocket to the temporary server that the same signal already stopped (a crashed
run was seen hanging there until kill -9). ``exit_within`` bounds all of it: once the command is over,
a daemon timer stops the temporary server and ends the process if it is still alive ``seconds`` later.
Everything `kept` itself writes (artifacts, run records) is committed before the command returns.

A SIGTERM ends the process the same way as a Ctrl-C: Prefect turns it into a crash of the flow run and
then re-delivers it to the handler it found, which is ``raise_terminated`` (``exit_on_sigterm``), so the
exception leaves the flow, `kept` prints one line and exits through the bounded shutdown, and Prefect's
temporary server is stopped, not orphaned (with Python's default handler the process would die on the
spot and leave the server running).
"""

from __future__ import annotations

import os
import signal
import sys
import threading

EXIT_GRACE_S = 20.0  # Prefect's own shutdown takes 1-5 s (it waits up to 5 s for its server to stop)


class Terminated(BaseException):
    """SIGTERM arrived (a BaseException, like KeyboardInterrupt, so no ``except Exception`` swallows it)."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"terminated by {signal.Signals(signum).name}")
        self.signum = signum


#: Every SIGTERM ``raise_terminated`` received: the command's failure is then the interruption, however a
#: library wrapped or replaced the ``Terminated`` it raised (flows/cli.py, ``_interrupting_signal``).
received_signals: list[int] = []


def raise_terminated(signum: int, frame: object) -> None:
    received_signals.append(signum)
    raise Terminated(signum)


def exit_on_sigterm() -> None:
    """SIGTERM raises ``Terminated`` in the main thread (call from the main thread)."""
    signal.signal(signal.SIGTERM, raise_terminated)


def stop_temporary_servers() -> None:
    """Kill the temporary Prefect API servers this process started (none if Prefect was never imported)."""
    server_module = sys.modules.get("prefect.server.api.server")
    if server_module is None:
        return
    for server in list(getattr(server_module.SubprocessASGIServer, "_instances", {}).values()):
        process = getattr(server, "server_process", None)
        if process is not None and process.poll() is None:
            process.kill()


def exit_within(seconds: float, code: int) -> threading.Thread:
    """Arm the timer: if the process still runs ``seconds`` from now, stop its servers and exit with ``code``."""

    def hard_exit() -> None:
        print(f"kept: Prefect's shutdown did not finish in {seconds:.0f} s; exiting", file=sys.stderr, flush=True)
        stop_temporary_servers()
        sys.stdout.flush()
        os._exit(code)

    timer = threading.Timer(seconds, hard_exit)
    timer.daemon = True  # must not itself keep the process alive
    timer.start()
    return timer

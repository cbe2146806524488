"""A `kept` process ends soon after its command does, whatever Prefect's shutdown waits on.

After a flow crashes (SIGTERM, Ctrl-C, a failing stage), Python's exit first joins every non-daemon
thread and then runs Prefect's exit handlers, which drain logs and events to the API and stop the
temporary server. Any of them can wait forever: a thread still blocked on a store lock, or an events
client retrying its websocket to the temporary server that the same signal already stopped (a crashed
run was seen hanging there until kill -9). ``exit_within`` bounds all of it: once the command is over,
a daemon timer stops the temporary server and ends the process if it is still alive ``seconds`` later.
Everything `kept` itself writes (artifacts, run records) is committed before the command returns.
"""

from __future__ import annotations

import os
import sys
import threading

EXIT_GRACE_S = 20.0  # Prefect's own shutdown takes 1-5 s (it waits up to 5 s for its server to stop)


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

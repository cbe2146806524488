"""Prefect settings for running offline by default. Import (and call) this before importing prefect.

Without ``PREFECT_API_URL`` the pipeline runs on Prefect's ephemeral server with a project-local
``PREFECT_HOME`` (``<repo>/.prefect``: SQLite DB, profiles), analytics off, and a server start-up
timeout long enough for a cold start on a fresh database (15–22 s measured on 2 cores, above Prefect's
20 s default; reference/prefect-notes.md §3.2). With ``PREFECT_API_URL`` set, it talks to that server.

Quiet by default (``verbose=False``): Prefect's console handler shows warnings and errors only (its INFO
lines, "Finished in state Completed()" and the like, still go to the API and the UI), libraries' progress
bars and warnings are off, and ``flows.console`` prints one line per stage. ``kept -v`` shows them all.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys
import warnings
from pathlib import Path

from flows.server import running_server_url

REPO_ROOT = Path(__file__).resolve().parents[1]


# Modules whose warnings the quiet console keeps: this project's own (a library's warning, such as the
# nuScenes devkit's divide-by-zero RuntimeWarning, is noise for a user of `kept`).
OWN_MODULES = r"^(?!(kept_lib|flows|tasks)(\.|$))"


def configure_prefect_env(home: Path | None = None, verbose: bool = False) -> None:
    """Set Prefect environment defaults (never overriding what the user has set); quiet unless ``verbose``."""
    os.environ.setdefault("PREFECT_HOME", str(home or REPO_ROOT / ".prefect"))
    os.environ.setdefault("DO_NOT_TRACK", "1")
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "INFO")
    # The ephemeral server binds 127.0.0.1; a user-started server should too unless told otherwise.
    os.environ.setdefault("PREFECT_SERVER_API_HOST", "127.0.0.1")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # never reach a model hub at run time
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    if not os.environ.get("PREFECT_API_URL") and (url := running_server_url()):
        os.environ["PREFECT_API_URL"] = url  # `kept server start`: no temporary server start-up per process
    if not os.environ.get("PREFECT_API_URL"):
        os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_ENABLED", "true")
    if not verbose:
        os.environ.setdefault("PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL", "WARNING")
        os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")  # transformers' "Loading weights" bars
        os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")
        # The variables above are read at import: libraries already imported (a second call in one
        # process, as in the tests) are told directly.
        if "huggingface_hub" in sys.modules:  # its submodules load lazily (2.x): ask for utils by name
            importlib.import_module("huggingface_hub.utils").disable_progress_bars()
        if "transformers" in sys.modules:
            sys.modules["transformers"].utils.logging.disable_progress_bar()
            sys.modules["transformers"].utils.logging.set_verbosity_error()
        if not sys.warnoptions:  # a user's -W / PYTHONWARNINGS wins
            warnings.filterwarnings("ignore", module=OWN_MODULES)


#: Prefect's loggers of flow and task runs. Their ERROR records ("Task run failed with exception ...",
#: "Finished in state Failed", "Crash detected!" after a SIGTERM, each with its traceback) tell of a
#: failure that `kept` reports itself: one `kept: ...` line for a user-caused one, the exception's
#: traceback for a bug. The quiet console leaves them out; Prefect's API and UI, and `kept -v`, keep them.
RUN_LOGGERS = ("prefect.flow_runs", "prefect.task_runs", "prefect.engine")
#: What Prefect's background services (EventsWorker, APILogWorker) say while draining their queues at exit.
DRAINING = "Still processing items"


class RunFailureFilter(logging.Filter):
    """Drops from a console handler the ERROR records of Prefect's run loggers (``RUN_LOGGERS``) and its
    services' queue-draining warnings at exit (``DRAINING``): noise after `kept`'s own last line."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.ERROR and record.name.startswith(RUN_LOGGERS):
            return False
        return not (record.name.endswith("Worker") and str(record.msg).startswith(DRAINING))


_RUN_FAILURE_FILTER = RunFailureFilter()


def set_console_level(verbose: bool = False) -> None:
    """Console handlers on the root logger (``kept``'s own, or Prefect's when it configured the root) show
    warnings and errors only, unless ``verbose``, and never Prefect's account of a failed run (which `kept`
    reports itself, see ``RUN_LOGGERS``). Records still reach every other handler, Prefect's API handler
    included. Call it again after importing Prefect: Prefect reads ``PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL``
    once, at import, which a second call in one process misses."""
    level = logging.NOTSET if verbose else logging.WARNING
    consoles = (sys.stderr, sys.stdout, sys.__stderr__, sys.__stdout__)
    for name in ("", "uvicorn", "fastapi"):
        for handler in logging.getLogger(name).handlers:
            if isinstance(handler, logging.StreamHandler) and handler.stream in consoles:
                handler.setLevel(level)
                if verbose:
                    handler.removeFilter(_RUN_FAILURE_FILTER)
                else:
                    handler.addFilter(_RUN_FAILURE_FILTER)

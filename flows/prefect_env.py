"""Prefect settings for running offline by default. Import (and call) this before importing prefect.

Without ``PREFECT_API_URL`` the pipeline runs on Prefect's ephemeral server with a project-local
``PREFECT_HOME`` (``<repo>/.prefect``: SQLite DB, profiles), analytics off, and a server start-up
timeout long enough for a cold start on a fresh database (15–22 s measured on 2 cores, above Prefect's
20 s default; reference/prefect-notes.md §3.2). With ``PREFECT_API_URL`` set, it talks to that server.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]


def configure_prefect_env(home: Path | None = None) -> None:
    """Set Prefect environment defaults (never overriding what the user has set)."""
    os.environ.setdefault("PREFECT_HOME", str(home or REPO_ROOT / ".prefect"))
    os.environ.setdefault("DO_NOT_TRACK", "1")
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "INFO")
    # The ephemeral server binds 127.0.0.1; a user-started server should too unless told otherwise.
    os.environ.setdefault("PREFECT_SERVER_API_HOST", "127.0.0.1")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # never reach a model hub at run time
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    if not os.environ.get("PREFECT_API_URL"):
        os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_ENABLED", "true")

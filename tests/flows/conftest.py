"""Fixtures of the end-to-end smoke tests: one full smoke run per test session, copied per test.

``full_store`` runs every KEPT stage once on the smoke world (about a minute on 2 cores); tests that
change something work on ``store_copy``, so only what their change reaches recomputes.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from _smoke import SHARED_SERVER, kept


@pytest.fixture(scope="session", autouse=True)
def shared_prefect_server():
    """Stops the session's shared Prefect server (started on first use, see ``_smoke.with_prefect_api``)."""
    yield
    SHARED_SERVER.stop()


@pytest.fixture(scope="session")
def prefect_home(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("prefect-home")


@pytest.fixture(scope="session")
def full_store(tmp_path_factory, prefect_home) -> Path:
    """A store holding one complete smoke run (its latest run record is that run, all stages computed)."""
    store = tmp_path_factory.mktemp("store")
    kept(store, prefect_home, "run", ephemeral=True)  # the user's default: a temporary server of its own
    return store


@pytest.fixture
def store_copy(full_store, tmp_path) -> Path:
    dst = tmp_path / "store"
    shutil.copytree(full_store, dst, ignore=shutil.ignore_patterns("_prefect"))  # Prefect cache records hold abs paths
    return dst

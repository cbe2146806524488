"""The Prefect settings the CLI applies: a server binds to 127.0.0.1 unless the user says otherwise."""

from __future__ import annotations

import pytest

from flows.prefect_env import configure_prefect_env

KEYS = ("PREFECT_SERVER_API_HOST", "PREFECT_HOME", "PREFECT_API_URL", "PREFECT_SERVER_EPHEMERAL_ENABLED",
        "HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE")


@pytest.fixture
def clean_env(monkeypatch):
    for k in KEYS:
        monkeypatch.delenv(k, raising=False)
    return monkeypatch


def test_server_binds_to_localhost_by_default(clean_env, tmp_path):
    import os

    configure_prefect_env(home=tmp_path)
    assert os.environ["PREFECT_SERVER_API_HOST"] == "127.0.0.1"
    assert os.environ["PREFECT_HOME"] == str(tmp_path)
    assert os.environ["HF_HUB_OFFLINE"] == "1" and os.environ["TRANSFORMERS_OFFLINE"] == "1"


def test_a_user_set_host_is_respected(clean_env, tmp_path):
    import os

    clean_env.setenv("PREFECT_SERVER_API_HOST", "0.0.0.0")
    configure_prefect_env(home=tmp_path)
    assert os.environ["PREFECT_SERVER_API_HOST"] == "0.0.0.0"


def test_prefect_settings_see_the_localhost_default(clean_env, tmp_path):
    configure_prefect_env(home=tmp_path)
    from prefect.settings import Settings

    assert Settings().server.api.host == "127.0.0.1"  # a fresh Settings reads the environment now

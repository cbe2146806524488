"""The Prefect settings the CLI applies: a server binds to 127.0.0.1 unless the user says otherwise."""

from __future__ import annotations

import pytest

from flows.prefect_env import configure_prefect_env

KEYS = ("PREFECT_SERVER_API_HOST", "PREFECT_HOME", "PREFECT_API_URL", "PREFECT_SERVER_EPHEMERAL_ENABLED",
        "HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE", "PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL",
        "HF_HUB_DISABLE_PROGRESS_BARS", "TRANSFORMERS_VERBOSITY")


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


def _warn_from(module: str) -> list[str]:
    """Messages of the warnings a function in ``module`` raises that get through the filters."""
    import warnings

    code = compile("import warnings\ndef emit():\n    warnings.warn('divide by zero', RuntimeWarning)\n", module, "exec")
    namespace = {"__name__": module}
    exec(code, namespace)
    with warnings.catch_warnings(record=True) as caught:
        namespace["emit"]()
    return [str(w.message) for w in caught]


def test_quiet_by_default_hides_prefect_info_and_library_warnings(clean_env, tmp_path, monkeypatch):
    import os
    import sys
    import warnings

    monkeypatch.setattr(sys, "warnoptions", [])
    with warnings.catch_warnings():  # the filters configure_prefect_env adds stay inside this block
        warnings.simplefilter("always")
        configure_prefect_env(home=tmp_path)
        assert os.environ["PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL"] == "WARNING"
        assert os.environ["HF_HUB_DISABLE_PROGRESS_BARS"] == "1"
        assert _warn_from("nuscenes.eval.common.utils") == []  # a library's warning: hidden
        assert _warn_from("kept_lib.evaluation.metrics") == ["divide by zero"]  # our own: shown
        assert _warn_from("kept_library_lookalike") == []


def test_verbose_leaves_prefect_and_library_output_alone(clean_env, tmp_path):
    import os
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        configure_prefect_env(home=tmp_path, verbose=True)
        assert "PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL" not in os.environ
        assert _warn_from("nuscenes.eval.common.utils") == ["divide by zero"]


def test_console_handlers_show_warnings_only_unless_verbose():
    import io
    import logging
    import sys

    from flows.prefect_env import set_console_level

    root = logging.getLogger()
    console, captured = logging.StreamHandler(sys.stderr), logging.StreamHandler(io.StringIO())
    root.addHandler(console)
    root.addHandler(captured)
    try:
        set_console_level(verbose=False)
        assert console.level == logging.WARNING and captured.level == logging.NOTSET  # only the terminal's
        set_console_level(verbose=True)
        assert console.level == logging.NOTSET
    finally:
        root.removeHandler(console)
        root.removeHandler(captured)

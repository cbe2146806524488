"""Which Prefect server a `kept` command would talk to, and whether it answers, without importing Prefect.

`kept run` asks before it starts anything: a run whose every planned stage is stored needs no Prefect at all
unless a server of the user's is configured (then the run goes through Prefect so that the server records
it); a configured server that does not answer is named in one line (``api_down_message``) instead of
Prefect's long traceback.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path


# How long `kept` waits for a configured Prefect server to answer before saying it is down: a stopped
# local server refuses at once; this bounds a host that drops the connection.
API_PROBE_TIMEOUT_S = 5.0


def configured_prefect_api() -> tuple[str, str] | None:
    """The server Prefect would talk to, and where that is set: ``PREFECT_API_URL`` in the environment, in the
    active profile of ``$PREFECT_HOME/profiles.toml``, or in ``prefect.toml`` of the working directory.

    Returns:
        (url, where it is set, for a message), or None: no server of the user's (Prefect starts its own).
    """
    if url := os.environ.get("PREFECT_API_URL"):
        return url, "PREFECT_API_URL in the environment"
    home = Path(os.environ.get("PREFECT_HOME") or "~/.prefect").expanduser()
    try:
        profiles = tomllib.loads((home / "profiles.toml").read_text(encoding="utf-8"))
        active = os.environ.get("PREFECT_PROFILE") or profiles.get("active", "ephemeral")
        profile = profiles.get("profiles", {}).get(active, {})
        if isinstance(profile, dict) and (url := profile.get("PREFECT_API_URL")):
            return str(url), f"PREFECT_API_URL of profile {active!r} in {home / 'profiles.toml'}"
    except (OSError, tomllib.TOMLDecodeError, AttributeError):
        pass
    try:
        local = tomllib.loads(Path("prefect.toml").read_text(encoding="utf-8"))
        if url := (local.get("api") or {}).get("url"):
            return str(url), f"api.url in {Path('prefect.toml').resolve()}"
    except (OSError, tomllib.TOMLDecodeError, AttributeError):
        pass
    return None


def prefect_api_configured() -> bool:
    """Whether Prefect would talk to a server of the user's (``configured_prefect_api``)."""
    return configured_prefect_api() is not None


def prefect_api_answers(url: str, timeout: float = API_PROBE_TIMEOUT_S) -> bool:
    """Whether anything answers HTTP at ``<url>/health``. Any HTTP status counts as an answer: a server that
    refuses us (a workspace without its key) is up, and Prefect's own error then says what it wants."""
    import urllib.error
    import urllib.request

    try:
        urllib.request.urlopen(url.rstrip("/") + "/health", timeout=timeout).close()
    except urllib.error.HTTPError:
        return True
    except (OSError, ValueError):  # refused, unreachable, timed out (URLError is an OSError); not a URL
        return False
    return True


def api_down_message(url: str, where: str) -> str:
    """One line for a configured server that does not answer: the URL, where it is set, the two ways out."""
    return (f"the Prefect server at {url} ({where}) does not answer: start it (`prefect server start`), "
            f"or unset that setting so that kept runs on a temporary server of its own")

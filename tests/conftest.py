"""Shared test setup: offline, quiet, deterministic; the toy pipeline package and tests.support importable."""

import os
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).parents[1]
ASSETS = Path(__file__).parent / "assets"
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
# The store's verified-hash cache (kept_lib.engine.hashcache) of this test session, not the user's ~/.cache/kept.
os.environ.setdefault("KEPT_HASH_CACHE", os.path.join(tempfile.mkdtemp(prefix="kept-test-hashes-"), "verified.sqlite"))
# the code-version digests (kept_lib.engine.code_digest_cache) of this test session, not the user's
os.environ.setdefault("KEPT_CODE_CACHE", os.path.join(tempfile.mkdtemp(prefix="kept-test-code-"), "code-digests.json"))
# a `kept server` the developer started is not the suite's: its processes never find one
os.environ.setdefault("KEPT_SERVER_HOME", tempfile.mkdtemp(prefix="kept-test-server-"))
# the suite signs its manifests with a key of its own (inherited by every kept subprocess), not the user's
os.environ.setdefault("KEPT_SIGNING_KEY", os.path.join(tempfile.mkdtemp(prefix="kept-test-key-"), "signing.key"))
if str(ASSETS) not in sys.path:
    sys.path.insert(0, str(ASSETS))
# tests.support (what tests and benches share, not shipped) is imported from the repo root, as the benches do
if str(REPO) not in sys.path:
    sys.path.append(str(REPO))

"""Security checks: no unpickling of anything read from disk; artifact paths cannot leave the store."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from kept_lib.engine.stage_api import ArtifactView, StageInputError

REPO = Path(__file__).parents[2]
SCANNED = ("kept_lib", "tasks", "flows")

#: Forbidden uses (regex on source with comments stripped) and why.
FORBIDDEN = {
    r"^\s*(import|from)\s+(pickle|cPickle|_pickle|dill|joblib|cloudpickle)\b": "a pickle-based serialiser",
    r"\b(pickle|cloudpickle|dill|joblib)\.(load|loads|Unpickler)\b": "unpickling",
    r"\bread_pickle\s*\(": "pandas.read_pickle unpickles",
    r"allow_pickle\s*=\s*True": "np.load with allow_pickle=True unpickles object arrays",
    r"trust_remote_code\s*=\s*True": "runs code shipped with a checkpoint",
}
#: Calls that are safe only with a keyword argument (checked on the whole, possibly multi-line, call).
GUARDED_CALLS = {r"\btorch\.load\s*\(": "weights_only=True", r"\bnp\.load\s*\(": "allow_pickle=False",
                 r"\bnumpy\.load\s*\(": "allow_pickle=False"}
#: (relative path, pattern) -> written justification.
_RESTRICTED = ("kept score reads other planners' {token: ndarray (6, 2)} pickles (Agent-Driver, OpenDriveVLA; "
               "issue 37.5) only through _RestrictedUnpickler, whose find_class admits numpy's array/scalar "
               "reconstruction and nothing else (tests/kept_lib/evaluation/test_planner_files.py refuses os.system, "
               "eval, custom classes)")
ALLOWLIST: dict[tuple[str, str], str] = {
    ("kept_lib/evaluation/planner_files.py", r"^\s*(import|from)\s+(pickle|cPickle|_pickle|dill|joblib|cloudpickle)\b"): _RESTRICTED,
    ("kept_lib/evaluation/planner_files.py", r"\b(pickle|cloudpickle|dill|joblib)\.(load|loads|Unpickler)\b"): _RESTRICTED,
}


def _sources():
    for top in SCANNED:
        yield from sorted((REPO / top).rglob("*.py"))


def _strip_comments(text: str) -> str:
    return "\n".join(line.split("#", 1)[0] if "#" in line and "'" not in line.split("#", 1)[0]
                     and '"' not in line.split("#", 1)[0] else line for line in text.splitlines())


def _call_text(text: str, start: int) -> str:
    """The text of the call whose '(' ends at ``start``, up to its matching ')'."""
    depth, i = 1, start
    while i < len(text) and depth:
        depth += {"(": 1, ")": -1}.get(text[i], 0)
        i += 1
    return text[start:i]


def test_no_pickle_or_unsafe_load_on_data_from_disk():
    offenders = []
    for path in _sources():
        rel = path.relative_to(REPO).as_posix()
        text = _strip_comments(path.read_text(encoding="utf-8"))
        for pattern, why in FORBIDDEN.items():
            for m in re.finditer(pattern, text, flags=re.MULTILINE):
                if (rel, pattern) not in ALLOWLIST:
                    line = text.count("\n", 0, m.start()) + 1
                    offenders.append(f"{rel}:{line}: {m.group(0).strip()!r} ({why})")
        for pattern, needed in GUARDED_CALLS.items():
            for m in re.finditer(pattern, text):
                call = _call_text(text, m.end())
                if needed.replace(" ", "") not in call.replace(" ", "") and (rel, pattern) not in ALLOWLIST:
                    line = text.count("\n", 0, m.start()) + 1
                    offenders.append(f"{rel}:{line}: {m.group(0)}...) without {needed}")
    assert not offenders, "unsafe deserialisation:\n  " + "\n  ".join(offenders)


def test_the_scan_catches_what_it_should(tmp_path, monkeypatch):
    bad = tmp_path / "kept_lib"
    bad.mkdir()
    (bad / "m.py").write_text("import pickle\nx = np.load(\n    p)\ny = torch.load(p, weights_only=True)  # fine\n")
    monkeypatch.setattr(__import__(__name__), "REPO", tmp_path)
    monkeypatch.setattr(__import__(__name__), "SCANNED", ("kept_lib",))
    with pytest.raises(AssertionError) as e:
        test_no_pickle_or_unsafe_load_on_data_from_disk()
    assert "import pickle" in str(e.value) and "np.load" in str(e.value) and "torch.load" not in str(e.value)


@pytest.mark.parametrize("relative", ["../other/manifest.json", "../../etc/passwd", "sub/../../x", "/etc/passwd"])
def test_artifact_view_file_cannot_leave_the_artifact(tmp_path, relative):
    art = tmp_path / "store" / "clips" / "key"
    (art / "sub").mkdir(parents=True)
    (tmp_path / "store" / "clips" / "other").mkdir()
    (tmp_path / "store" / "clips" / "other" / "manifest.json").write_text("{}")
    view = ArtifactView("clips", "key", art)
    with pytest.raises(StageInputError, match="points outside artifact clips/key"):
        view.file(relative)


def test_artifact_view_file_refuses_a_symlink_out_of_the_artifact(tmp_path):
    art = tmp_path / "art"
    art.mkdir()
    (tmp_path / "secret").write_text("x")
    (art / "link").symlink_to(tmp_path / "secret")
    with pytest.raises(StageInputError, match="points outside"):
        ArtifactView("s", "k", art).file("link")
    (art / "ok.txt").write_text("y")
    assert ArtifactView("s", "k", art).file("ok.txt") == (art / "ok.txt").resolve()

"""The per-user code digest cache: a warm cache gives every stage the code version a cold computation
gives, without parsing a file; a changed file misses; a damaged, oversized or planted cache file counts as
empty; a link at its name is replaced, never written through."""

import json
import os
import sys
from pathlib import Path

import pytest

from kept_lib.engine import code_digest_cache, codeversion


def _forget_in_process_caches(monkeypatch) -> None:
    """A new process: no loaded cache object, no in-process parse caches."""
    code_digest_cache._cache_at.cache_clear()
    for obj in vars(codeversion).values():
        if callable(getattr(obj, "cache_clear", None)) and obj is not codeversion._package_dir:
            obj.cache_clear()


def _kept_versions() -> dict[str, tuple[str, list[str]]]:
    from kept_lib.pipeline import KEPT

    return {s.name: codeversion.code_version(s.entry) for s in KEPT.graph.stages}


@pytest.fixture
def cache_file(tmp_path, monkeypatch) -> Path:
    path = tmp_path / "cache" / "code-digests.json"
    monkeypatch.setenv(code_digest_cache.CACHE_ENV, str(path))
    _forget_in_process_caches(monkeypatch)
    return path


def _no_parsing(monkeypatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError("a warm cache parsed a source file")

    monkeypatch.setattr(codeversion, "_parse_source", refuse)


def test_warm_cache_gives_every_stage_the_cold_version_without_parsing(cache_file, monkeypatch):
    cold = _kept_versions()
    assert cache_file.is_file()
    _forget_in_process_caches(monkeypatch)
    _no_parsing(monkeypatch)
    assert _kept_versions() == cold


def test_versions_without_any_cache_equal_the_cached_ones(cache_file, monkeypatch, tmp_path):
    _kept_versions()
    _forget_in_process_caches(monkeypatch)
    warm = _kept_versions()
    blocked = tmp_path / "not-a-folder"
    blocked.write_text("a file where the cache folder would be")
    monkeypatch.setenv(code_digest_cache.CACHE_ENV, str(blocked / "code-digests.json"))  # cannot be written
    _forget_in_process_caches(monkeypatch)
    assert _kept_versions() == warm


def test_a_changed_module_misses_the_warm_cache(cache_file, monkeypatch, tmp_path):
    copy = tmp_path / "toy_kept"
    import shutil

    shutil.copytree(Path(__file__).parents[1] / "assets" / "toy_kept", copy)
    from tests.support.imports import importable_from

    for name in [m for m in sys.modules if m == "toy_kept" or m.startswith("toy_kept.")]:
        monkeypatch.delitem(sys.modules, name)  # an imported toy_kept would be found first (find_spec), not the copy
    with importable_from(tmp_path, monkeypatch):
        assert codeversion.module_file("toy_kept.helpers") == copy / "helpers.py"
        before = codeversion.code_version("toy_kept.double")
        helpers = copy / "helpers.py"
        helpers.write_text(helpers.read_text() + "\nEXTRA_CONSTANT = 2\n")
        _forget_in_process_caches(monkeypatch)
        after = codeversion.code_version("toy_kept.double")
        assert "toy_kept.helpers" in before[1] and after[0] != before[0]
        helpers.write_text(helpers.read_text().replace("\nEXTRA_CONSTANT = 2\n", ""))
        _forget_in_process_caches(monkeypatch)
        assert codeversion.code_version("toy_kept.double") == before


@pytest.mark.parametrize(
    "content",
    [
        b"{not json",
        b"[]",
        json.dumps({"scheme": "ast-v0", "sources": {}}).encode(),
        json.dumps({"scheme": code_digest_cache.SCHEME, "sources": []}).encode(),
        b" " * (code_digest_cache.MAX_BYTES + 1),
        b"\xff\xfe",
    ],
    ids=["broken", "list", "other-scheme", "sources-list", "oversized", "not-utf8"],
)
def test_a_damaged_cache_file_counts_as_empty(cache_file, monkeypatch, content):
    cold = _kept_versions()
    cache_file.write_bytes(content)
    _forget_in_process_caches(monkeypatch)
    assert _kept_versions() == cold
    assert json.loads(cache_file.read_text())["scheme"] == code_digest_cache.SCHEME  # rewritten whole


def test_entries_of_the_wrong_shape_are_not_used(cache_file, monkeypatch):
    cold = _kept_versions()
    data = json.loads(cache_file.read_text())
    for entry in data["sources"].values():
        if "digest" in entry:
            entry["digest"] = "not a digest"
        for module in entry.get("imports", {}):
            entry["imports"][module] = ["../../etc/passwd", 3]
        for name in entry.get("slices", {}):
            entry["slices"][name] = ["0" * 63, []]
    cache_file.write_text(json.dumps(data))
    _forget_in_process_caches(monkeypatch)
    assert _kept_versions() == cold


def test_a_link_at_the_cache_name_is_replaced_not_written_through(cache_file, monkeypatch, tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    cache_file.parent.mkdir(parents=True)
    os.symlink(victim, cache_file)
    _kept_versions()
    assert victim.read_text() == "keep me"
    assert not cache_file.is_symlink() and json.loads(cache_file.read_text())["sources"]


def test_the_cache_keeps_at_most_max_sources(cache_file, monkeypatch):
    monkeypatch.setattr(code_digest_cache, "MAX_SOURCES", 5)
    _kept_versions()
    assert len(json.loads(cache_file.read_text())["sources"]) == 5

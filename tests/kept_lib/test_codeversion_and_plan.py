import shutil
import sys
from pathlib import Path

import pytest

from kept_lib import codeversion
from kept_lib.configuration import ConfigError, load_config, parse_override
from kept_lib.pipeline import plan

ASSETS = Path(__file__).parents[1] / "assets"


@pytest.fixture
def toy_pkg(tmp_path, monkeypatch):
    """A private copy of the toy pipeline package, so a test can edit its modules."""
    shutil.copytree(ASSETS / "toy_kept", tmp_path / "toy_kept")
    monkeypatch.syspath_prepend(str(tmp_path))
    for name in [m for m in sys.modules if m.startswith("toy_kept")]:
        monkeypatch.delitem(sys.modules, name)
    codeversion._package_dir.cache_clear()
    yield tmp_path / "toy_kept"
    codeversion._package_dir.cache_clear()


def test_closure_follows_imports_and_parent_packages(toy_pkg):
    mods = codeversion.module_closure("toy_kept.double")
    assert mods == ["toy_kept", "toy_kept.double", "toy_kept.helpers"]
    assert "toy_kept.helpers" not in codeversion.module_closure("toy_kept.source")


def test_closure_sees_imports_inside_functions_and_relative(toy_pkg):
    (toy_pkg / "lazy.py").write_text("def f():\n    from .helpers import scale\n    import toy_kept.total\n")
    assert {"toy_kept.helpers", "toy_kept.total"} <= set(codeversion.module_closure("toy_kept.lazy"))


def test_editing_a_helper_changes_only_its_users(toy_pkg):
    before = {m: codeversion.code_version(f"toy_kept.{m}")[0] for m in ("source", "double", "total")}
    (toy_pkg / "helpers.py").write_text((toy_pkg / "helpers.py").read_text() + "\n# changed\n")
    after = {m: codeversion.code_version(f"toy_kept.{m}")[0] for m in ("source", "double", "total")}
    assert before["double"] != after["double"]
    assert before["source"] == after["source"] and before["total"] == after["total"]


def test_plan_keys_change_for_stage_and_descendants_only(toy_pkg):
    from toy_kept.graph import TOY

    cfg = load_config(TOY.config_model)
    p1 = {s.name: s.key for s in plan(TOY.graph, cfg).stages}
    assert list(p1) == ["source", "double", "total"]  # flaky is switched off
    p2 = {s.name: s.key for s in plan(TOY.graph, load_config(TOY.config_model, overrides=["double.factor=3"])).stages}
    assert p2["source"] == p1["source"] and p2["double"] != p1["double"] and p2["total"] != p1["total"]
    assert plan(TOY.graph, cfg, until="double").names == ["source", "double"]
    cfg_flaky = load_config(TOY.config_model, overrides=["flaky.enabled=true"])
    assert "flaky" in plan(TOY.graph, cfg_flaky)
    # store/run sections are not in any key: moving the store or hiding progress changes nothing
    p3 = {s.name: s.key for s in plan(TOY.graph, load_config(TOY.config_model, overrides=["store.root=/elsewhere", "run.show_progress=true"])).stages}
    assert p3 == p1


def test_overrides_and_errors(tmp_path):
    from toy_kept.config import ToyConfig

    assert parse_override("a.b=3") == (["a", "b"], 3)
    assert parse_override("a=[1, 2]") == (["a"], [1, 2])
    assert parse_override("a=true") == (["a"], True)
    with pytest.raises(ConfigError, match="key=value"):
        parse_override("nonsense")
    with pytest.raises(ConfigError, match=r"source\.n: .*greater than or equal to 1"):
        load_config(ToyConfig, overrides=["source.n=0"])
    with pytest.raises(ConfigError, match=r"source\.colour: Extra inputs"):
        load_config(ToyConfig, overrides=["source.colour=red"])
    f = tmp_path / "c.yaml"
    f.write_text("source:\n  n: 7\ndouble:\n  factor: 4\n")
    cfg = load_config(ToyConfig, [f], ["double.factor=5"])
    assert (cfg.source.n, cfg.double.factor) == (7, 5)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(ToyConfig, [tmp_path / "missing.yaml"])


def test_kept_lib_never_imports_prefect():
    root = Path(__file__).parents[2] / "kept_lib"
    offenders = [
        str(p.relative_to(root))
        for p in root.rglob("*.py")
        if any(line.strip().startswith(("import prefect", "from prefect")) for line in p.read_text().splitlines())
    ]
    assert offenders == []


def test_source_parse_retries_cpython_spurious_recursion_depth_error(monkeypatch, tmp_path):
    """CPython 3.11's AST builder can raise a spurious SystemError in a threaded process (python/cpython#106905,
    seen in CI beside a Dask client); the parse is retried, and any other SystemError still propagates."""
    import ast

    from kept_lib import codeversion

    src = tmp_path / "m.py"
    src.write_text("import os\n")
    real_parse, calls = ast.parse, []

    def flaky(source, filename="<unknown>"):
        calls.append(filename)
        if len(calls) == 1:
            raise SystemError("AST constructor recursion depth mismatch (before=57, after=77)")
        return real_parse(source, filename=filename)

    monkeypatch.setattr(codeversion.ast, "parse", flaky)
    assert isinstance(codeversion._parse(src), ast.Module) and len(calls) == 2

    def broken(source, filename="<unknown>"):
        raise SystemError("something else")

    monkeypatch.setattr(codeversion.ast, "parse", broken)
    with pytest.raises(SystemError, match="something else"):
        codeversion._parse(src)

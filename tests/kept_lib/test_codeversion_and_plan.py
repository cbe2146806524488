import shutil
import sys
from pathlib import Path

import pytest

from kept_lib.engine import codeversion
from kept_lib.engine.config_loading import ConfigError, load_config, parse_override
from kept_lib.engine.dag import plan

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
    (toy_pkg / "helpers.py").write_text((toy_pkg / "helpers.py").read_text().replace("v * factor", "factor * v"))
    after = {m: codeversion.code_version(f"toy_kept.{m}")[0] for m in ("source", "double", "total")}
    assert before["double"] != after["double"]
    assert before["source"] == after["source"] and before["total"] == after["total"]


TWO_STAGES = """
from kept_lib.engine.stage_api import stage
from toy_kept.helpers import scale

LIMIT = 3


def _clip(values):
    return values[:LIMIT]


def _unused():
    return 0


@stage("left", sections=("source",))
def run_left(ctx):
    return {"n": len(_clip(ctx.config))}


@stage("right", sections=("source",))
def run_right(ctx):
    from toy_kept import total  # lazy: still part of this stage's code

    return {"n": len(scale([1], 2))}
"""


def test_two_stages_in_one_module_have_independent_code_versions(toy_pkg):
    """A package's stage.py holds several stages: a stage's code version is its own function, the
    module-level names it reads (transitively) and the modules those import, not the whole file."""
    module = toy_pkg / "pair.py"

    def versions(source):
        module.write_text(source)
        codeversion._normalised_digest.cache_clear()
        return {f: codeversion.code_version(f"toy_kept.pair:{f}") for f in ("run_left", "run_right")}

    base = versions(TWO_STAGES)
    assert "toy_kept.total" in base["run_right"][1] and "toy_kept.helpers" in base["run_right"][1]
    assert "toy_kept.total" not in base["run_left"][1] and "toy_kept.helpers" not in base["run_left"][1]
    left, right = (lambda v: (v["run_left"][0], v["run_right"][0]))(base)
    # edit one stage's body: only that stage changes
    v = versions(TWO_STAGES.replace("len(scale([1], 2))", "len(scale([1], 3))"))
    assert (v["run_left"][0], v["run_right"][0] != right) == (left, True)
    # a helper or constant only the left stage reads: only left changes
    for edit in (("values[:LIMIT]", "values[:LIMIT + 1]"), ("LIMIT = 3", "LIMIT = 4")):
        v = versions(TWO_STAGES.replace(*edit))
        assert v["run_left"][0] != left and v["run_right"][0] == right, edit
    # the declaration is code too (a config section moves the key)
    v = versions(TWO_STAGES.replace('@stage("right", sections=("source",))', '@stage("right", sections=("double",))'))
    assert v["run_right"][0] != right and v["run_left"][0] == left
    # an unused function, a docstring, a comment: nothing changes
    v = versions(TWO_STAGES.replace("return 0", "return 1").replace("def run_left(ctx):", 'def run_left(ctx):\n    """Doc."""  # note'))
    assert (v["run_left"][0], v["run_right"][0]) == (left, right)
    # a module the right stage imports lazily
    total = toy_pkg / "total.py"
    total.write_text(total.read_text() + "\nEXTRA = 1\n")
    v = versions(TWO_STAGES)
    assert v["run_right"][0] != right and v["run_left"][0] == left


def test_every_kept_stage_version_is_its_function_slice():
    """KEPT's entries are module:function, and two stages sharing a stage.py get different versions."""
    from kept_lib.pipeline import KEPT

    cfg = KEPT.load_config()
    planned = plan(KEPT.graph, cfg).stages
    assert all(":" in s.entry for s in planned)
    by_module: dict[str, set[str]] = {}
    for s in planned:
        by_module.setdefault(s.entry.partition(":")[0], set()).add(s.code_version)
    shared = {m: v for m, v in by_module.items() if sum(1 for s in planned if s.entry.startswith(m + ":")) > 1}
    assert shared and all(len(v) > 1 for v in shared.values())


def _toy_keys():
    from toy_kept.graph import TOY

    return {s.name: s.key for s in plan(TOY.graph, load_config(TOY.config_model, overrides=["flaky.enabled=true"])).stages}


def test_comment_docstring_and_formatting_edits_keep_every_key(toy_pkg):
    before = _toy_keys()
    helpers = toy_pkg / "helpers.py"
    helpers.write_text(
        '"""Helpers of the toy pipeline."""\n\n# a comment\n'
        'def scale(values,   factor):\n    """Multiply every value."""\n\n'
        "    return [  # one per input\n        v * factor for v in values\n    ]\n"
    )
    (toy_pkg / "double.py").write_text((toy_pkg / "double.py").read_text() + "\n\n# trailing note\n")
    assert _toy_keys() == before
    helpers.write_text(helpers.read_text().replace("v * factor", "v * factor + 0"))  # a real edit
    after = _toy_keys()
    users = {s for s in before if "toy_kept.helpers" in codeversion.module_closure(f"toy_kept.{s}")}
    assert users == {"double"}
    # the users and their descendants get new keys; every other stage keeps its key
    assert {s for s in before if after[s] != before[s]} == {"double", "total"}


def test_string_constants_that_are_not_docstrings_are_code():
    """A string statement after the first is no docstring, and a string value is data: both count."""
    norm = codeversion.normalised_code
    base = "def f():\n    'doc'\n    return 'a'\n"
    assert norm(base) == norm(base.replace("'doc'", "'other doc'")) == norm("def f():\n    return 'a'\n")
    assert norm(base) != norm(base.replace("'a'", "'b'"))
    assert norm(base) != norm("def f():\n    'doc'\n    x = 1\n    'late'\n    return 'a'\n")
    assert norm("class C:\n    'doc'\n    x = 1\n") == norm("class C:\n    x = 1\n")
    assert norm("x = 1\n") != norm("x = 2\n") and norm("f(a=1)\n") != norm("f(b=1)\n")


def test_docstring_edit_in_the_stage_api_keeps_every_kept_stage_key(tmp_path, monkeypatch):
    """A typo fix in engine/stage_api.py (imported by every stage) must not recompute all stages; a code edit in
    kb/index.py changes the stages that import it and their descendants, no other."""
    from kept_lib.pipeline import KEPT

    copy = tmp_path / "kept_lib"
    shutil.copytree(Path(codeversion.__file__).parents[1], copy, ignore=shutil.ignore_patterns("__pycache__"))
    real = codeversion._package_dir
    monkeypatch.setattr(codeversion, "_package_dir", lambda top: copy if top == "kept_lib" else real(top))
    cfg = load_config(KEPT.config_model)

    def keys():
        return {s.name: s.key for s in plan(KEPT.graph, cfg).stages}

    before = keys()
    api = copy / "engine" / "stage_api.py"
    src = api.read_text()
    api.write_text(src.replace('"""', '"""Typo fixed. ', 1) + "\n# a new comment\n")
    assert api.read_text() != src and keys() == before
    index = copy / "kb" / "index.py"
    index.write_text(index.read_text() + "\n_EDITED = True\n")
    after = keys()
    changed = {s for s in before if after[s] != before[s]}
    users = {s.name for s in KEPT.graph.stages if "kept_lib.kb.index" in codeversion.code_version(s.entry)[1]}
    assert users and changed != set(before)
    downstream = {s for s in before if any(u in KEPT.graph.ancestors(s, cfg) for u in users)}
    assert changed == downstream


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

    from kept_lib.engine import codeversion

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

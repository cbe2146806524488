"""The shape of the code (issue 18): stages declared once in their package's stage.py, cheap to plan,
no import cycles, and no long module that mixes jobs."""

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).parents[2]
HEAVY = ("torch", "transformers", "peft", "timm", "pandas", "pyarrow", "PIL", "hnswlib", "sklearn", "nuscenes", "prefect")

# Modules over ~400 lines, each with its one job. A new long module must either be split or say here what
# its one job is; an entry that is no longer long must be removed (the list cannot rot).
ONE_JOB_MODULES = {
    "kept_lib/finetune/train.py": "the LoRA training loop, in named steps",
    "kept_lib/vlm/constrained.py": "constrained decoding of the output contract (its automaton, the per-vocabulary "
                                   "token tables, the logits processor and its number choice)",
}


def _modules(root: Path):
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(REPO)
        name = ".".join(rel.with_suffix("").parts).removesuffix(".__init__")
        yield name, path


def _module_level_imports(name: str, path: Path, known: set[str]) -> set[str]:
    """First-party modules imported by statements at module level (imports inside functions run later)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    is_pkg = path.name == "__init__.py"
    package = name.split(".") if is_pkg else name.split(".")[:-1]
    found: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = ".".join(package[: len(package) - node.level + 1] + ([node.module] if node.module else [])) if node.level else node.module
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names)
    return {m for m in found if m in known and m != name}


def test_no_import_cycle_at_module_level():
    modules = dict(_modules(REPO / "kept_lib"))
    graph = {n: _module_level_imports(n, p, set(modules)) for n, p in modules.items()}
    # a package's __init__ importing its own submodules is how packages re-export; that is no cycle
    graph = {n: {m for m in deps if not (m.startswith(n + ".") and modules[n].name == "__init__.py")} for n, deps in graph.items()}
    state: dict[str, int] = {}
    cycles = []

    def visit(n, path):
        state[n] = 1
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                cycles.append(path[path.index(m):] + [m] if m in path else [n, m])
            elif m not in state:
                visit(m, path + [m])
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_every_stage_is_declared_in_its_packages_stage_module():
    from kept_lib.pipeline import KEPT

    for spec in KEPT.graph.stages:
        assert spec.module.startswith("kept_lib.") and spec.module.endswith(".stage"), (spec.name, spec.module)
        assert spec.run.__name__ in spec.entry


def test_planning_imports_no_heavy_library():
    """`kept plan` and a fully cached `kept run` import every stage.py to read the declarations: the
    algorithm modules (torch, transformers, pandas, ...) load only inside a stage that computes."""
    code = ("import sys; from kept_lib.pipeline import KEPT; from kept_lib.engine.dag import plan; "
            "plan(KEPT.graph, KEPT.load_config()); "
            f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True).stdout
    assert out.strip() == ""


def test_long_modules_have_one_job():
    long = {str(p.relative_to(REPO)) for root in ("kept_lib", "flows", "tasks") for _, p in _modules(REPO / root)
            if len(p.read_text(encoding="utf-8").splitlines()) > 400}
    assert long <= set(ONE_JOB_MODULES), f"long modules that mix jobs or need a line in ONE_JOB_MODULES: {sorted(long - set(ONE_JOB_MODULES))}"
    assert set(ONE_JOB_MODULES) <= long, f"no longer long, remove from ONE_JOB_MODULES: {sorted(set(ONE_JOB_MODULES) - long)}"


def test_shipped_packages_never_import_test_support():
    """What only tests and benches use (tests/support: the stand-in checkpoints, the KB's synthetic vectors)
    stays out of the wheel: no module of kept_lib, flows or tasks imports it, at module level or inside a function."""
    found = []
    for root in ("kept_lib", "flows", "tasks"):
        for name, path in _modules(REPO / root):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                mods = ([a.name for a in node.names] if isinstance(node, ast.Import)
                        else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
                found += [f"{name}: {m}" for m in mods if m == "tests" or m.startswith("tests.")]
    assert not found, found

"""The code version of a stage: a hash of every first-party module its entry point can import.

Prefect's TASK_SOURCE hashes only a task's own body, so a change in a helper module would leave a stale
cache (reference/prefect-notes.md §1.3.2). Here the entry module's source is parsed (never imported,
which keeps planning fast and side-effect free), its imports of the same top-level package are followed
transitively — including imports inside functions — and the sources of the whole closure, plus the
``__init__.py`` of every package on the way, are hashed together.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
from functools import lru_cache
from pathlib import Path

# Modules that cannot change what a stage computes (progress bars, logging). Editing them must not
# invalidate every artifact in the store.
RESULT_NEUTRAL_MODULES = frozenset({"kept_lib.progress"})


@lru_cache(maxsize=None)
def _package_dir(top: str) -> Path:
    spec = importlib.util.find_spec(top)
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError(f"package {top!r} not found")
    return Path(next(iter(spec.submodule_search_locations)))


def module_file(name: str) -> Path | None:
    """Source file of a first-party module, found on disk without importing it."""
    top, *rest = name.split(".")
    base = _package_dir(top).joinpath(*rest)
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


_PARSE_ATTEMPTS = 3


def _parse(path: Path) -> ast.Module:
    """``ast.parse`` of a source file, retried on CPython 3.11's spurious ``SystemError: AST constructor
    recursion depth mismatch`` (python/cpython#106905: the AST builder's depth counter can be left off by
    an earlier failed construction in a threaded process, e.g. beside a Dask client's threads; fixed in
    later releases). The source is parsed again from scratch, so a retry cannot give a different tree."""
    source = path.read_text(encoding="utf-8")
    for _ in range(_PARSE_ATTEMPTS - 1):
        try:
            return ast.parse(source, filename=str(path))
        except SystemError as e:
            if "recursion depth mismatch" not in str(e):
                raise
    return ast.parse(source, filename=str(path))  # the last attempt raises whatever it raises


def _imports(name: str, path: Path) -> set[str]:
    """Module names imported anywhere in ``path`` (absolute, and relative resolved against ``name``)."""
    st = path.stat()
    # Parsed once per process per file version: one plan parses ~280 files, and commands that plan several
    # configs (`kept results --spread-run`, the ablations, tests) would otherwise repeat it each time.
    return set(_imports_of_version(name, str(path), st.st_mtime_ns, st.st_size))


@lru_cache(maxsize=4096)
def _imports_of_version(name: str, path_str: str, mtime_ns: int, size: int) -> frozenset[str]:
    return frozenset(_parse_imports(name, Path(path_str)))


def _parse_imports(name: str, path: Path) -> set[str]:
    tree = _parse(path)
    is_pkg = path.name == "__init__.py"
    package_parts = name.split(".") if is_pkg else name.split(".")[:-1]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package_parts[: len(package_parts) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            found.add(mod)
            # `from pkg import sub` may import a submodule rather than a name
            found.update(f"{mod}.{alias.name}" for alias in node.names if alias.name != "*")
    return found


def module_closure(entry: str) -> list[str]:
    """All first-party modules (same top-level package as ``entry``) reachable from ``entry``, sorted."""
    top = entry.split(".")[0]
    seen: set[str] = set()
    stack = [entry]
    while stack:
        name = stack.pop()
        if name in seen:
            continue
        path = module_file(name)
        if path is None:
            continue
        seen.add(name)
        parts = name.split(".")
        stack.extend(".".join(parts[:i]) for i in range(1, len(parts)))  # parent packages' __init__
        stack.extend(m for m in _imports(name, path) if m.split(".")[0] == top and m not in seen)
    return sorted(seen - RESULT_NEUTRAL_MODULES)


def code_version(entry: str) -> tuple[str, list[str]]:
    """(hash of the sources of ``module_closure(entry)``, the module list)."""
    modules = module_closure(entry)
    if entry.split(".")[0] and not modules:
        raise ModuleNotFoundError(f"stage entry module {entry!r} not found")
    h = hashlib.sha256()
    for name in modules:
        h.update(name.encode())
        h.update(b"\0")
        h.update(module_file(name).read_bytes())  # type: ignore[union-attr]
        h.update(b"\0")
    return h.hexdigest()[:16], modules

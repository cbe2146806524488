"""The code version of a stage: a hash of every first-party module its entry point can import.

Prefect's TASK_SOURCE hashes only a task's own body, so a change in a helper module would leave a stale
cache (reference/prefect-notes.md §1.3.2). Here the entry module's source is parsed (never imported,
which keeps planning fast and side-effect free), its imports of the same top-level package are followed
transitively — including imports inside functions — and the code of the whole closure, plus the
``__init__.py`` of every package on the way, is hashed together.

What is hashed is each module's syntax tree, not its bytes: comments, blank lines, formatting and the
docstrings of modules, classes and functions are not part of it, so fixing a typo in a docstring keeps
every artifact key (on real data a recomputation of all stages takes hours). Any other edit -- a
statement, a name, a constant, a default argument -- changes the tree and so the key of every stage
whose closure holds the module. The one behaviour a docstring can still have, ``__doc__`` read at run
time, is not used for results anywhere in kept_lib (an ``argparse`` description at most).
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
from functools import lru_cache
from pathlib import Path

from kept_lib.engine.code_digest_cache import shared_cache

# Modules that cannot change what a stage computes (progress bars, logging). Editing them must not
# invalidate every artifact in the store.
RESULT_NEUTRAL_MODULES = frozenset({"kept_lib.engine.progress"})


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
    """``ast.parse`` of a source file (see :func:`_parse_source`)."""
    return _parse_source(path.read_text(encoding="utf-8"), str(path))


def _parse_source(source: str, filename: str) -> ast.Module:
    """``ast.parse`` of ``source``, retried on CPython 3.11's spurious ``SystemError: AST constructor
    recursion depth mismatch`` (python/cpython#106905: the AST builder's depth counter can be left off by
    an earlier failed construction in a threaded process, e.g. beside a Dask client's threads; fixed in
    later releases). The source is parsed again from scratch, so a retry cannot give a different tree."""
    for _ in range(_PARSE_ATTEMPTS - 1):
        try:
            return ast.parse(source, filename=filename)
        except SystemError as e:
            if "recursion depth mismatch" not in str(e):
                raise
    return ast.parse(source, filename=filename)  # the last attempt raises whatever it raises


_DOCSTRING_OWNERS = (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)


def _is_docstring(stmt: ast.stmt) -> bool:
    return isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant) and isinstance(stmt.value.value, str)


def _canonical(node: object) -> str:
    """A text form of an AST with no positions, in which a field that is None or an empty list is left out.

    Leaving out empty fields keeps the text the same across Python 3.10-3.13 for the same source (3.12 adds
    ``type_params=[]`` to every function and class), so a cache filled on one interpreter serves another.
    """
    if isinstance(node, ast.AST):
        fields = []
        for name in node._fields:
            value = getattr(node, name, None)
            if value is None or value == []:
                continue
            fields.append(f"{name}={_canonical(value)}")
        return f"{type(node).__name__}({','.join(fields)})"
    if isinstance(node, list):
        return "[" + ",".join(_canonical(v) for v in node) + "]"
    return repr(node)


def normalised_code(source: str, filename: str = "<module>") -> str:
    """The text that stands for ``source`` in a code version: its syntax tree without docstrings.

    A docstring is the first statement of a module, class or function body when it is a string
    literal; it is dropped (a body left empty stays empty, which no real source can produce, so it
    cannot collide with ``pass``). Comments and formatting never reach the tree.
    """
    return _canonical(_normalised_tree(source, filename))


def _normalised_tree(source: str, filename: str) -> ast.Module:
    """The parsed ``source`` with docstrings (and 3.12's empty f-string parts) removed: see normalised_code."""
    tree = _parse_source(source, filename)
    for node in ast.walk(tree):
        if isinstance(node, _DOCSTRING_OWNERS) and node.body and _is_docstring(node.body[0]):
            node.body = node.body[1:]
        elif isinstance(node, ast.JoinedStr):
            # CPython 3.12 adds an empty literal to some f-string format specs (f"{x:<{w}}"); it formats to
            # nothing, and leaving it out gives 3.10, 3.11, 3.12 and 3.13 the same text for kept_lib
            node.values = [v for v in node.values if not (isinstance(v, ast.Constant) and v.value == "")]
    return tree


@lru_cache(maxsize=1024)
def _normalised_digest(source: str, filename: str) -> str:
    """sha256 of :func:`normalised_code`, cached by the source text (a changed file is parsed again)."""
    return hashlib.sha256(normalised_code(source, filename).encode()).hexdigest()


def _read_source(path: Path) -> tuple[str, str]:
    """(text, sha256 of the bytes) of a source file: the sha256 keys the per-user digest cache."""
    data = path.read_bytes()
    return data.decode("utf-8"), hashlib.sha256(data).hexdigest()


def _module_digest(path: Path) -> str:
    """:func:`_normalised_digest` of a source file, remembered across processes by its bytes' sha256."""
    source, sha = _read_source(path)
    cache = shared_cache()
    if (known := cache.digest(sha)) is None:
        known = _normalised_digest(source, str(path))
        cache.remember_digest(sha, known)
    return known


def _imports(name: str, path: Path) -> frozenset[str]:
    """Module names imported anywhere in ``path`` (absolute, and relative resolved against ``name``),
    remembered across processes by the source bytes' sha256."""
    source, sha = _read_source(path)
    cache = shared_cache()
    if (known := cache.imports(sha, name)) is not None:
        return frozenset(known)
    found = _imports_in_source(name, path.name == "__init__.py", source, str(path))
    cache.remember_imports(sha, name, list(found))
    return found


@lru_cache(maxsize=1024)
def _imports_in_source(name: str, is_pkg: bool, source: str, filename: str) -> frozenset[str]:
    """:func:`_imports` of a module's source text (cached by the text: planning 13 stages reads each module
    once per stage, and a module whose text changed is parsed again)."""
    return _imports_in_nodes(name, is_pkg, [_parse_source(source, filename)])


def _imports_in_nodes(name: str, is_pkg: bool, nodes: list[ast.AST]) -> frozenset[str]:
    """Module names imported anywhere inside ``nodes`` of module ``name``."""
    package_parts = name.split(".") if is_pkg else name.split(".")[:-1]
    found: set[str] = set()
    for node in (n for root in nodes for n in ast.walk(root)):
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
    return frozenset(found)


def module_closure(entry: str) -> list[str]:
    """All first-party modules (same top-level package as ``entry``) reachable from ``entry``, sorted."""
    return _closure(entry.split(".")[0], [entry])


def _closure(top: str, roots: list[str]) -> list[str]:
    """First-party modules of package ``top`` reachable from ``roots`` (and their packages), sorted."""
    seen: set[str] = set()
    stack = list(roots)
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


def _bound_names(node: ast.stmt) -> set[str]:
    """Names a module-level statement binds (def, class, assignment, import)."""
    if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
        return {node.name}
    if isinstance(node, (ast.Import, ast.ImportFrom)):
        return {(alias.asname or alias.name).split(".")[0] for alias in node.names}
    targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]
    return {n.id for t in targets if t is not None for n in ast.walk(t) if isinstance(n, ast.Name)}


def function_slice(module: str, function: str) -> tuple[list[ast.stmt], str]:
    """The module-level statements of ``module`` that function ``function`` needs: its own ``def``
    (decorators included), then every module-level def, class, constant and import whose name it (or
    one of those, transitively) reads. Returns them in source order, and their normalised text.

    This is what makes two stages in one ``stage.py`` independent: editing one stage function, or a
    helper only it calls, leaves the other stage's code version alone.
    """
    path = module_file(module)
    if path is None:
        raise ModuleNotFoundError(f"stage entry module {module!r} not found")
    tree = _normalised_tree(path.read_text(encoding="utf-8"), str(path))
    binders: dict[str, list[ast.stmt]] = {}
    for stmt in tree.body:
        for name in _bound_names(stmt):
            binders.setdefault(name, []).append(stmt)
    if function not in binders:
        raise ModuleNotFoundError(f"stage entry {module}:{function} not found")
    chosen: dict[int, ast.stmt] = {}
    stack = list(binders[function])
    while stack:
        stmt = stack.pop()
        if id(stmt) in chosen:
            continue
        chosen[id(stmt)] = stmt
        read = {n.id for n in ast.walk(stmt) if isinstance(n, ast.Name)}
        stack.extend(b for name in read for b in binders.get(name, ()) if id(b) not in chosen)
    ordered = [stmt for stmt in tree.body if id(stmt) in chosen]
    return ordered, _canonical(ordered)


def code_version(entry: str) -> tuple[str, list[str]]:
    """(hash of the code a stage runs, the first-party modules it spans).

    ``entry`` is ``"module:function"`` (a stage) or a module name. For a stage, the code is
    :func:`function_slice` of its module plus the normalised code of every first-party module that slice
    imports, transitively (:func:`module_closure` of each); for a module, its whole closure.
    """
    module, _, function = entry.partition(":")
    top = module.split(".")[0]
    if not function:
        return _version_of(module_closure(module), entry)
    own_digest, imported = _function_slice_facts(module, function)
    parts = module.split(".")
    roots = [m for m in imported if m.split(".")[0] == top] + [".".join(parts[:i]) for i in range(1, len(parts))]
    modules = [m for m in _closure(top, roots) if m != module]
    h = hashlib.sha256(b"ast-fn-v1\0")  # the scheme: a stage function's slice + its modules' normalised code
    h.update(f"{entry}\0{own_digest}\0".encode())
    _update_with_modules(h, modules)
    shared_cache().save()
    return h.hexdigest()[:16], sorted([module, *modules])


def _function_slice_facts(module: str, function: str) -> tuple[str, frozenset[str]]:
    """(sha256 of :func:`function_slice`'s text, the modules the slice imports), remembered across
    processes by the module source's sha256."""
    path = module_file(module)
    if path is None:
        raise ModuleNotFoundError(f"stage entry module {module!r} not found")
    _, sha = _read_source(path)
    cache = shared_cache()
    entry = f"{module}:{function}"
    if (known := cache.function_slice(sha, entry)) is not None:
        return known[0], frozenset(known[1])
    nodes, own_text = function_slice(module, function)
    imported = _imports_in_nodes(module, path.name == "__init__.py", nodes)
    own_digest = hashlib.sha256(own_text.encode()).hexdigest()
    cache.remember_function_slice(sha, entry, own_digest, list(imported))
    return own_digest, imported


def _version_of(modules: list[str], entry: str) -> tuple[str, list[str]]:
    if entry.split(".")[0] and not modules:
        raise ModuleNotFoundError(f"stage entry module {entry!r} not found")
    h = hashlib.sha256(b"ast-v1\0")  # the scheme: "ast-v1" hashes normalised_code, not file bytes
    _update_with_modules(h, modules)
    shared_cache().save()
    return h.hexdigest()[:16], modules


def _update_with_modules(h, modules: list[str]) -> None:
    for name in modules:
        path = module_file(name)
        h.update(name.encode())
        h.update(b"\0")
        h.update(_module_digest(path).encode())  # type: ignore[arg-type]
        h.update(b"\0")

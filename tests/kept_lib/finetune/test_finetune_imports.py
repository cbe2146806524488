"""Layering rules: kept_lib.finetune never imports prefect; its config imports only pydantic and stdlib."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PKG = Path(__file__).resolve().parents[3] / "kept_lib" / "finetune"


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.add(node.module.split(".")[0])
    return out


def test_no_prefect_anywhere():
    for f in PKG.rglob("*.py"):
        assert "prefect" not in _imports(f), f


def test_config_imports_only_pydantic_and_stdlib():
    allowed = set(sys.stdlib_module_names) | {"pydantic", "__future__", "kept_lib"}
    mods = _imports(PKG / "config.py")
    assert mods <= allowed, mods - allowed

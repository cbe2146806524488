import ast
from pathlib import Path

import pytest
from pydantic import ValidationError

from kept_lib.vlm.config import PredictConfig, VLMConfig


def test_defaults_are_valid_and_documented():
    v, p = VLMConfig(), PredictConfig()
    assert v.model == "tiny" and v.image_size == (56, 56) and v.device == "auto"
    assert p.subset == "test" and p.top_k == 2 and p.constrained and not p.do_sample
    src = Path(__import__("kept_lib.vlm.config", fromlist=["x"]).__file__).read_text()
    for cls in (VLMConfig, PredictConfig):
        for name in cls.model_fields:
            line = next(ln for ln in src.splitlines() if ln.strip().startswith(f"{name}:"))
            assert "#" in line, f"{cls.__name__}.{name} has no inline comment"


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"image_width": 60}, "image_width"),
        ({"image_height": 28}, "image_height"),
        ({"tiny_hidden_size": 100, "tiny_num_heads": 3}, "divisible"),
        ({"tiny_num_kv_heads": 3}, "tiny_num_kv_heads"),
        ({"device": "tpu"}, "device"),
        ({"bogus": 1}, "bogus"),
    ],
)
def test_vlm_config_rejects_with_field_name(kwargs, field):
    with pytest.raises(ValidationError) as e:
        VLMConfig(**kwargs)
    assert field in str(e.value)


@pytest.mark.parametrize(
    "kwargs, field",
    [({"top_k": 6}, "top_k"), ({"top_k": -1}, "top_k"), ({"batch_size": 0}, "batch_size"),
     ({"on_failure": "drop"}, "on_failure"), ({"top_p": 0.0}, "top_p"), ({"limit": 0}, "limit")],
)
def test_predict_config_rejects_with_field_name(kwargs, field):
    with pytest.raises(ValidationError) as e:
        PredictConfig(**kwargs)
    assert field in str(e.value)


def _import_roots(module: str) -> tuple[set[str], set[str]]:
    """(top-level packages, kept_lib modules) that ``module``'s source imports."""
    path = Path(__import__(module, fromlist=["x"]).__file__)
    roots, kept = set(), set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
            [node.module] if isinstance(node, ast.ImportFrom) and node.module else [])
        for name in names:
            (kept if name.startswith("kept_lib.") else roots).add(name.split(".")[0] if not name.startswith("kept_lib.") else name)
    return roots, kept


def test_config_module_imports_only_pydantic_and_stdlib():
    """The config is cheap to import (no torch / transformers): pydantic, the stdlib, and kept_lib modules that
    themselves import only the stdlib (the input protocols)."""
    import sys

    allowed = {"pydantic", "__future__"} | set(sys.stdlib_module_names)
    roots, kept = _import_roots("kept_lib.vlm.config")
    assert roots <= allowed, roots
    for module in kept:
        inner_roots, inner_kept = _import_roots(module)
        assert inner_roots <= allowed - {"pydantic"} and not inner_kept, (module, inner_roots, inner_kept)


def test_kept_lib_vlm_never_imports_prefect():
    pkg = Path(__import__("kept_lib.vlm", fromlist=["x"]).__file__).parent
    for f in pkg.glob("*.py"):
        assert "prefect" not in f.read_text(), f

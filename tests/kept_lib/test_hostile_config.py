"""A config file from anyone: parsing is bounded and every failure is one ConfigError line (issue 36, point 5)."""

from __future__ import annotations

import time

import numpy as np
import pytest
import yaml

from kept_lib.engine import config_loading as C
from kept_lib.engine.config_loading import ConfigError, parse_override, read_yaml
from kept_lib.pipeline import KEPT


def billion_laughs(levels: int = 9, indent: str = "  ") -> str:
    """``levels`` anchors, each a list of 9 aliases of the one before: 9**levels strings from ~50 bytes a level."""
    lines = [f"{indent}- &l0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    lines += [f"{indent}- &l{i} [{', '.join([f'*l{i - 1}'] * 9)}]" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


def _load(tmp_path, text: str | bytes, overrides=()):
    path = tmp_path / "hostile.yaml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    t0 = time.monotonic()
    with pytest.raises(ConfigError) as e:
        KEPT.load_config([path], list(overrides))
    assert time.monotonic() - t0 < 10  # refused, not expanded
    message = str(e.value)
    assert "\n" not in message and len(message) < 1_000, message[:2_000]
    return message


def test_a_billion_laughs_under_an_unknown_key_is_refused_before_expansion(tmp_path):
    message = _load(tmp_path, "bomb:\n" + billion_laughs())
    assert "hostile.yaml expands to more than 100,000 values through its aliases" in message


def test_a_billion_laughs_inside_a_known_field_is_refused(tmp_path):
    message = _load(tmp_path, "encoder:\n  epochs:\n" + billion_laughs(indent="    "))
    assert "expands to more than 100,000 values" in message


def test_a_smaller_bomb_that_parses_is_echoed_in_a_bounded_line(tmp_path):
    """9**4 strings pass the expansion bound; the validation error names the field and shows a cut-short value."""
    message = _load(tmp_path, "encoder:\n  epochs:\n" + billion_laughs(levels=4, indent="    "))
    assert message.startswith("invalid config in ") and "encoder.epochs: Input should be a valid integer" in message
    assert "..." in message


@pytest.mark.parametrize("text, named", [
    ("encoder: " + "[" * 100_000 + "]" * 100_000 + "\n", "nests deeper than 64 levels (line 1"),
    ("encoder:\n  epochs: &a [*a]\n", "nests deeper than 64 levels (aliases included)"),
    ("a0: &a0 [1]\n" + "".join(f"a{i}: &a{i} [*a{i - 1}]\n" for i in range(1, 80)), "aliases included"),
    (b"encoder:\n  epochs: 3  # caf\xe9\n", "is not UTF-8 text (byte 0xe9 at offset 27)"),
    ("#" + "x" * 1_000_001 + "\n", "is larger than 1,000,000 bytes"),
    ("encoder:\n  epochs: [1, 2\n", "is not valid YAML: "),
    ("encoder:\n  " + "k" * 200_000 + ": 1\n", "is not valid YAML"),
])
def test_hostile_documents_end_in_one_line_naming_the_file(tmp_path, text, named):
    message = _load(tmp_path, text)
    assert str(tmp_path / "hostile.yaml") in message and named in message, message


def test_an_override_is_parsed_within_the_same_bounds():
    with pytest.raises(ConfigError, match="nests deeper than 64 levels") as e:
        parse_override("encoder.epochs=" + "[" * 5_000 + "]" * 5_000)
    assert len(str(e.value)) < 600
    assert parse_override("encoder.epochs=[1, [2, 3]]") == (["encoder", "epochs"], [1, [2, 3]])


def test_read_yaml_refuses_what_is_not_a_regular_file(tmp_path):
    with pytest.raises(ConfigError, match="is not a regular file"):
        read_yaml(tmp_path)
    with pytest.raises(ConfigError, match="does not exist"):
        read_yaml(tmp_path / "none.yaml")


def _expanded_count(value) -> tuple[int, int]:
    """Oracle: (values, height) of a constructed YAML value, counted the naive way (every alias visited again)."""
    if isinstance(value, dict):
        parts = [_expanded_count(x) for kv in value.items() for x in kv]
    elif isinstance(value, list):
        parts = [_expanded_count(x) for x in value]
    else:
        return 1, 0
    return 1 + sum(p[0] for p in parts), max((p[1] + 1 for p in parts), default=0)


def test_the_expansion_bound_counts_what_a_naive_walk_of_the_document_counts(monkeypatch):
    """Property: on random alias-sharing documents the memoised count equals the naive one (values and
    height), and the loader refuses exactly the documents whose naive count is over the bounds."""
    monkeypatch.setattr(C, "MAX_YAML_NODES", 400)
    monkeypatch.setattr(C, "MAX_YAML_DEPTH", 12)
    rng = np.random.RandomState(0)
    refused = accepted = 0
    for _ in range(150):
        n = rng.randint(1, 10)
        lines = []
        for i in range(n):
            items = [f"*a{j}" for j in rng.randint(max(0, i - 3), i, size=rng.randint(0, 6))] if i else []
            items += ["x"] * rng.randint(0, 3)
            body = f"[{', '.join(items)}]" if rng.rand() < 0.7 else "{" + ", ".join(
                f"k{m}: {it}" for m, it in enumerate(items)) + "}"
            lines.append(f"a{i}: &a{i} {body}")
        text = "\n".join(lines) + "\n"
        naive = _expanded_count(yaml.safe_load(text))
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        over = naive[0] > 400 or naive[1] + 1 > 12
        if over:
            with pytest.raises(C._Unbounded):
                yaml.load(text, Loader=C._BoundedLoader)
            refused += 1
        else:
            assert C._expanded_size(node, 1, {}) == naive, text
            assert yaml.load(text, Loader=C._BoundedLoader) == yaml.safe_load(text)
            accepted += 1
    assert refused > 10 and accepted > 10, (refused, accepted)


def test_thousands_of_invalid_fields_list_the_first_few_and_count_the_rest(tmp_path):
    path = tmp_path / "many.yaml"
    path.write_text("encoder:\n" + "".join(f"  bad{i}: 1\n" for i in range(5_000)))
    with pytest.raises(ConfigError) as e:
        KEPT.load_config([path])
    lines = str(e.value).splitlines()
    assert lines[0] == "invalid config (5000 fields):" and len(lines) == 1 + C.MAX_ERROR_FIELDS
    assert lines[-1].startswith("  encoder.bad9: ") and "; ... and 4990 more" in lines[-1]

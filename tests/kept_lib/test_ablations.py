import pytest

from kept_lib.ablations import markdown_table, variants


def test_variants_cover_the_paper_tables():
    assert len(variants("stages")) == 4
    assert [v.overrides for v in variants("top_k")] == [(f"predict.top_k={k}",) for k in range(5)]
    assert {v.labels["Encoder"] for v in variants("encoder")} == {"spatial_only", "frequency_only", "full"}
    assert len(variants("retrieval")) == 4
    assert variants("backbones", ["/m/Qwen2-VL-2B", "tiny"])[0].overrides == ("vlm.model=/m/Qwen2-VL-2B",)
    with pytest.raises(ValueError, match="backbones"):
        variants("backbones")
    with pytest.raises(ValueError, match="unknown ablation"):
        variants("colour")


def test_markdown_table():
    import pandas as pd

    md = markdown_table(pd.DataFrame({"Top-K": [0, 2], "L2_avg": [1.23456, 0.5]}))
    assert md.splitlines() == ["| Top-K | L2_avg |", "|---|---|", "| 0 | 1.235 |", "| 2 | 0.500 |"]

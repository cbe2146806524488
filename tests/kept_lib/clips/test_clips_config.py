"""ClipsConfig / SplitConfig: defaults are the demo, validators name the field and the reason."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from kept_lib.clips.config import ClipsConfig, SplitConfig


def test_defaults_are_the_contract():
    c = ClipsConfig()
    assert (c.history_frames, c.future_frames, c.stride) == (6, 6, 1)
    assert c.finetune_sft_stride == 7 and c.navigation == "command" and c.on_missing_image == "fail"
    s = SplitConfig()
    assert s.proportions == {"encoder": 10000.0, "finetune": 10000.0, "kb": 10000.0, "val": 4000.0}
    assert s.eval_split == "val"


def test_eval_on_official_test_is_refused_with_reason():
    with pytest.raises(ValidationError, match="without annotations"):
        SplitConfig(eval_split="test")
    with pytest.raises(ValidationError, match="eval_split"):
        SplitConfig(eval_split="mini_val")


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        ({"history_frames": 5}, "history_frames must be 6"),
        ({"future_frames": 12}, "future_frames must be 6"),
        ({"finetune_sft_stride": 0}, r"finetune_sft_stride\n.*greater than or equal to 1"),  # pydantic Field(ge=1)
        ({"vqa_min_visibility": 5}, "vqa_min_visibility"),
        ({"vqa_max_distance_m": 0.0}, r"vqa_max_distance_m\n.*greater than 0"),
        ({"vqa_max_distance_m": float("nan")}, "vqa_max_distance_m"),  # NaN fails gt=0 as it failed the old check
        ({"eval_agents_subsets": ["val", "nope"]}, "eval_agents_subsets has unknown subsets"),
        ({"navigation": "waypoint", "waypoint_steps": 40}, "waypoint_steps"),
        ({"unknown_field": 1}, "unknown_field"),
    ],
)
def test_clips_validators_name_the_field(kwargs, needle):
    with pytest.raises(ValidationError, match=needle):
        ClipsConfig(**kwargs)


@pytest.mark.parametrize(
    "props, needle",
    [
        ({"encoder": 1, "finetune": 1, "kb": 1}, "exactly the keys"),
        ({"encoder": -1, "finetune": 1, "kb": 1, "val": 1}, ">= 0"),
        ({"encoder": 0, "finetune": 0, "kb": 0, "val": 0}, "must not all be 0"),
    ],
)
def test_split_proportions_validated(props, needle):
    with pytest.raises(ValidationError, match=needle):
        SplitConfig(proportions=props)


def test_canonical_order_so_equal_configs_hash_equal():
    a = ClipsConfig(eval_agents_subsets=["test", "val", "test"])
    assert a.eval_agents_subsets == ["val", "test"]
    b = SplitConfig(proportions={"val": 4, "kb": 10, "finetune": 10, "encoder": 10})
    assert list(b.proportions) == ["encoder", "finetune", "kb", "val"]

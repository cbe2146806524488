"""The input protocol is one config field; everything else about it is derived or refused with a clear line."""

from __future__ import annotations

import pytest

from kept_lib.config import PipelineConfig
from kept_lib.engine.config_loading import ConfigError, load_config
from kept_lib.input_protocol import INPUT_PROTOCOLS, get_input_protocol
from kept_lib.vlm.config import VLMConfig


def test_four_protocols_cover_every_combination_and_mark_like_table_2():
    assert {(p.ego_status, p.command) for p in INPUT_PROTOCOLS.values()} == {(a, b) for a in (0, 1) for b in (0, 1)}
    assert INPUT_PROTOCOLS["paper_ego"].ego_status and not INPUT_PROTOCOLS["no_command"].command
    assert get_input_protocol("paper_ego").marks == "*†" and get_input_protocol("no_command").marks == ""
    with pytest.raises(ValueError, match="paper_no_ego"):
        get_input_protocol("paper")


@pytest.mark.parametrize("name", list(INPUT_PROTOCOLS))
def test_vlm_switches_are_derived_from_the_protocol(name):
    v = VLMConfig(input_protocol=name)
    assert (v.include_ego_status, v.include_command) == (INPUT_PROTOCOLS[name].ego_status, INPUT_PROTOCOLS[name].command)
    assert "include_ego_status" not in v.model_dump()  # one field in the artifact keys: the protocol


def test_old_key_and_inconsistent_navigation_are_refused_naming_the_field(tmp_path):
    old = tmp_path / "old.yaml"
    old.write_text("vlm:\n  include_ego_status: false\n")
    with pytest.raises(ConfigError, match="vlm.*input_protocol: paper_no_ego"):
        load_config(PipelineConfig, [old])
    with pytest.raises(ConfigError, match="clips.navigation is 'none'"):
        load_config(PipelineConfig, [], ["vlm.input_protocol=paper_no_ego", "clips.navigation=none"])
    cfg = load_config(PipelineConfig, [], ["vlm.input_protocol=no_command", "clips.navigation=none"])
    assert not cfg.vlm.include_command

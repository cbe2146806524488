"""How evaluate reads the predictions it scores."""

from kept_lib.evaluation.predictions import kept_input_protocol


def test_kept_input_protocol_lookup():
    assert kept_input_protocol({"vlm": {"input_protocol": "no_command"}}) == "no_command"
    assert kept_input_protocol({"vlm": {"include_ego_status": False}}) is None  # before protocols: "?"
    assert kept_input_protocol({"predict": {"top_k": 2}}) is None

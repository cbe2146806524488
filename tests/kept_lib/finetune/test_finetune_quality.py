"""The quality script's baselines work under every input protocol (no "Current speed" needed in the text)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from kept_lib.evaluation.baselines import constant_velocity_current_speed, constant_velocity_last_displacement
from kept_lib.finetune.quality import cv_baselines
from kept_lib.input_protocol import INPUT_PROTOCOLS
from kept_lib.vlm.prompts import build_messages
from kept_lib.vlm.scene_inputs import SceneInputs


def _sample(protocol: str) -> dict:
    p = INPUT_PROTOCOLS[protocol]
    hx, hy = np.array([-9, -7.5, -6, -4.5, -3, -1.5, 0.0]), np.array([0, 0, 0, 0, 0, -0.4, 0.0])
    scene = SceneInputs(None, None, hx, hy, np.full(7, 3.1), 3.1, 0.2, 0.0, 0.0, "KEEP FORWARD",
                        future=(1.5 * np.arange(1, 7), np.zeros(6), np.full(6, 3.0)))
    msgs = build_messages(scene, [scene], p.ego_status, with_answer=True, include_command=p.command)
    return {"id": "c/x", "clip_id": "scene-1/x", "messages": msgs[:-1], "answer": msgs[-1]["content"][0]["text"]}


@pytest.mark.parametrize("protocol", list(INPUT_PROTOCOLS))
def test_cv_baselines_from_the_past_states_and_the_clip_row(protocol):
    sample = _sample(protocol)
    clips = pd.DataFrame({"clip_id": ["scene-1/x"], "speed_mps": [3.1]})
    got = cv_baselines([sample], clips)
    hx, hy = np.zeros((1, 7)), np.zeros((1, 7))
    hx[0, 5], hy[0, 5] = -1.5, -0.4
    np.testing.assert_allclose(got["constant_velocity_last_displacement"], constant_velocity_last_displacement(hx, hy))
    np.testing.assert_array_equal(got["constant_velocity_current_speed"], constant_velocity_current_speed(np.array([3.1])))
    assert cv_baselines([sample])["constant_velocity_current_speed"] is None  # no clip rows: not guessed from text
    with pytest.raises(ValueError, match="scene-1/x"):
        cv_baselines([sample], clips.assign(clip_id=["other"]))

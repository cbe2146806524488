"""eval_agents rows: the agents of each clip's valid future keyframes, in the clip's t0 ego frame."""

from __future__ import annotations

import numpy as np


def test_eval_agents_in_t0_frame(fixture_result):
    ea = fixture_result.eval_agents
    c = fixture_result.clips["encoder"]
    assert len(ea["clip_id"]) == 8 * 6 * 5  # 8 clips x 6 steps x 5 agents
    assert set(ea["step"]) == set(range(1, 7))
    lead = ea["instance_token"] == "scene-line-inst-lead"
    # the lead car rides 15 m ahead with a 0.1 rad offset: at step k it is at (5 * 0.5 k + 15, 0)
    np.testing.assert_allclose(ea["x"][lead], 2.5 * ea["step"][lead] + 15.0, atol=1e-6)
    np.testing.assert_allclose(ea["y"][lead], 0.0, atol=1e-6)
    np.testing.assert_allclose(ea["yaw"][lead], 0.1, atol=1e-9)
    np.testing.assert_allclose(ea["width"][lead], 2.0)
    np.testing.assert_allclose(ea["length"][lead], 4.5)
    assert set(ea["clip_id"]) == set(c["clip_id"])
    assert set(ea["category"]) == {"vehicle.car", "human.pedestrian.adult", "vehicle.truck"}

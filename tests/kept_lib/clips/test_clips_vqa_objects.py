"""vqa_objects rows: the CAM_FRONT-visible objects at each t0, checked against the devkit's own projection."""

from __future__ import annotations

import math

import numpy as np
import pytest


def test_vqa_objects_match_the_devkit(fixture_result, fixture_nusc):
    """Each VQA row equals the devkit's own box_in_image + view_points computation for that box."""
    from nuscenes.utils.geometry_utils import BoxVisibility, view_points

    vqa = fixture_result.vqa_objects
    got = {(s, i): k for k, (s, i) in enumerate(zip(vqa["sample_token"], vqa["instance_token"]))}
    expected = {}
    for sample_token in fixture_result.clips["finetune"]["sample_token"]:
        sample = fixture_nusc.get("sample", sample_token)
        sd_token = sample["data"]["CAM_FRONT"]
        _, boxes, k = fixture_nusc.get_sample_data(sd_token, box_vis_level=BoxVisibility.ANY)
        sd = fixture_nusc.get("sample_data", sd_token)
        pose = fixture_nusc.get("ego_pose", sd["ego_pose_token"])
        for box in boxes:
            ann = fixture_nusc.get("sample_annotation", box.token)
            dist = math.hypot(ann["translation"][0] - pose["translation"][0],
                              ann["translation"][1] - pose["translation"][1])
            if int(ann["visibility_token"]) < 2 or dist > 50.0:
                continue
            uv = view_points(box.corners(), k, normalize=True)[:2]
            box2d = (max(uv[0].min(), 0), max(uv[1].min(), 0), min(uv[0].max(), 640), min(uv[1].max(), 480))
            expected[(sample_token, ann["instance_token"])] = (dist, box2d, ann["size"])
    assert set(got) == set(expected)
    assert {i.rsplit("-", 1)[1] for _, i in got} == {"lead", "ped"}  # rear, far and hidden are filtered
    for key, (dist, box2d, size) in expected.items():
        row = got[key]
        assert vqa["distance"][row] == pytest.approx(dist, abs=1e-6)
        got_box = [vqa[f"box2d_{n}"][row] for n in ("x0", "y0", "x1", "y1")]
        np.testing.assert_allclose(got_box, box2d, atol=1e-6)
        np.testing.assert_allclose([vqa["width"][row], vqa["length"][row], vqa["height"][row]], size)
        assert vqa["visibility"][row] == 4

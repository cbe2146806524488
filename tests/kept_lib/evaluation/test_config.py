import pytest
from pydantic import ValidationError

from kept_lib.evaluation.config import BaselinesConfig, EvaluateConfig, get_protocol, list_protocols


def test_frozen_protocols():
    assert {"uniad_noavg", "stp3_temavg", "vad_temavg"} <= set(list_protocols())
    p = get_protocol("uniad_noavg")
    assert p.horizon_mode == "noavg" and p.n_cells == 200 and not p.include_pedestrians
    # the legacy footprint sits 0.5 m ahead of the LiDAR point, the grid centre on the t0 LiDAR
    assert p.ego_box_center_ahead_m == 0.5 and p.grid_origin == "lidar" and p.lidar_ahead_m == pytest.approx(0.985793)
    assert (p.grid_rows, p.grid_cols, p.forward_rounding) == ("forward", "right", "floor")
    assert get_protocol("vad_temavg").forward_rounding == "ceil"
    assert get_protocol("stp3_temavg").grid_origin == "rear_axle" and get_protocol("stp3_temavg").grid_cols == "left"
    with pytest.raises(ValidationError):
        p.horizon_mode = "temavg"  # frozen
    with pytest.raises(ValueError, match="unknown eval protocol"):
        get_protocol("nope")


def test_config_validation_names_the_field():
    assert EvaluateConfig().failure_policy == "stay_still"
    with pytest.raises(ValidationError, match="protocols"):
        EvaluateConfig(protocols=["uniad_noavg", "made_up"])
    with pytest.raises(ValidationError, match="extra"):
        EvaluateConfig(typo=1)
    with pytest.raises(ValidationError, match="mlp.train_subset"):
        BaselinesConfig(subsets=["finetune"])
    with pytest.raises(ValidationError, match="methods"):
        BaselinesConfig(methods=[])


def test_named_protocols_score_the_lidar_origin_and_their_variants_keep_their_own_names():
    for name in ("uniad_noavg", "vad_temavg", "stp3_temavg"):
        named, variant = get_protocol(name), get_protocol(name + "_rear_axle")
        assert named.trajectory_point == ("uniad_sdc_box" if name == "uniad_noavg" else "future_lidar_origin")
        assert variant.trajectory_point == "rear_axle"
        # everything else (reduction, samples, classes, axes, footprint) is the same protocol
        same = {k: v for k, v in named.model_dump().items() if k not in ("name", "description", "trajectory_point")}
        assert same == {k: v for k, v in variant.model_dump().items() if k not in ("name", "description", "trajectory_point")}
    authors, with_z = get_protocol("kept_authors"), get_protocol("kept_authors_z")
    assert (authors.collision_metric, authors.sample_filter, authors.trajectory_point) == ("object_level", "valid_steps", "rear_axle")
    assert not authors.object_level_height_overlap and with_z.object_level_height_overlap
    assert authors.object_level_inflate_m == 0.1 and authors.ego_height_m == 1.5
    assert "kept_authors" in EvaluateConfig().protocols  # its own table next to UniAD and ST-P3

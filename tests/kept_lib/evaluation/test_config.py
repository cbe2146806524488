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

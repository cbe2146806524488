import pytest
import numpy as np
from pyquaternion import Quaternion

from kept_lib.evaluation.report_figures import project_to_image


def test_project_to_image_hand_calibration():
    # camera 1.5 m ahead of the rear axle, 1.5 m up, looking forward (z_cam = x_ego, x_cam = -y_ego, y_cam = -z_ego)
    R = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # camera -> ego
    calib = {"translation": [1.5, 0.0, 1.5], "rotation": list(Quaternion(matrix=R).elements),
             "camera_intrinsic": [[100, 0, 50], [0, 100, 40], [0, 0, 1]]}
    pts = np.array([[11.5, 0, 0], [11.5, 2, 0], [0.0, 0, 0]])
    uv, front = project_to_image(pts, calib)
    np.testing.assert_allclose(uv[0], [50, 55])  # 10 m ahead, 1.5 m below the camera
    np.testing.assert_allclose(uv[1], [30, 55])  # 2 m to the left -> 20 px left
    assert front.tolist() == [True, True, False]  # the rear axle is behind the camera


# ------------------------------------------------------------------ issue 37.6: what a reader trips on

import pandas as pd  # noqa: E402

from kept_lib.evaluation.report import _html_table, report_tables  # noqa: E402
from kept_lib.evaluation.report_figures import (  # noqa: E402
    _upper_limit, horizon_panels, render_horizon_charts)
from kept_lib.evaluation.tables import METRIC_COLUMNS  # noqa: E402


def _per_step(protocols_l2: dict[str, float]) -> pd.DataFrame:
    """KEPT, a baseline and stay still over six steps; each protocol scales L2 by its factor."""
    rows = []
    for proto, scale in protocols_l2.items():
        for method, slope in (("KEPT", 1.0), ("constant_velocity", 0.8), ("stay_still", 8.0)):
            for step in range(1, 7):
                rows.append({"protocol": proto, "method": method, "time_s": 0.5 * step,
                             "L2": scale * slope * step * 0.5, "Col": 0.1 * step})
    return pd.DataFrame(rows)


def test_a_far_outlier_is_left_off_the_scale_and_close_curves_are_not():
    top, off = _upper_limit({"KEPT": np.array([1.0, 5.0]), "cv": np.array([1.0, 4.0]), "stay_still": np.array([8.0, 25.0])})
    assert off == ["stay_still"] and top == pytest.approx(5.0 * 1.15)
    top, off = _upper_limit({"KEPT": np.array([1.0, 5.0]), "cv": np.array([1.0, 4.0]), "x": np.array([1.0, 9.0])})
    assert off == [] and top == pytest.approx(9.0 * 1.15)
    top, off = _upper_limit({"KEPT": np.array([1.0, 80.0]), "cv": np.array([1.0, 4.0]), "x": np.array([1.0, 9.0])},
                            keep="KEPT")
    assert off == [] and top == pytest.approx(80.0 * 1.15)  # the method the report is about is never hidden
    assert _upper_limit({"KEPT": np.zeros(6), "cv": np.zeros(6)})[0] == 1.0  # no collisions: a readable 0-1 axis


def test_l2_is_drawn_once_per_set_of_scored_points_and_collision_once_per_protocol():
    same = horizon_panels(_per_step({"uniad_noavg": 1.0, "stp3_temavg": 1.0}))
    assert [(c, t) for c, t, _ in same] == [("L2", "L2 per step (m): uniad_noavg, stp3_temavg"),
                                            ("Col", "collision per step (%): uniad_noavg grid"),
                                            ("Col", "collision per step (%): stp3_temavg grid")]
    other = horizon_panels(_per_step({"uniad_noavg": 1.0, "kept_authors": 1.1}))
    assert [c for c, _, _ in other] == ["L2", "L2", "Col", "Col"]
    assert render_horizon_charts(_per_step({"uniad_noavg": 1.0, "kept_authors": 1.1}))[:8] == b"\x89PNG\r\n\x1a\n"


def _table() -> pd.DataFrame:
    row = {c: 1.234 for c in METRIC_COLUMNS}
    return pd.DataFrame([{"protocol": "uniad_noavg", "method": "KEPT", "input_protocol": "paper_ego", **row,
                          "n_samples": 224.0, "n_failed": 0.0, "parse_rate": 1.0, "n_fallback_used": 0.0,
                          "failure_policy": "stay_still"}])


def test_the_metric_table_is_split_so_it_fits_and_counts_print_as_whole_numbers():
    metrics, bookkeeping = report_tables(_table())
    assert list(metrics.columns) == ["protocol", "method", *METRIC_COLUMNS]
    assert metrics["method"].iloc[0] == "KEPT*†"  # paper_ego reads the ego status and the GT-derived command
    assert list(bookkeeping.columns) == ["method", "input_protocol", "n_samples", "n_failed",
                                         "parse_rate", "n_fallback_used", "failure_policy"]
    two = pd.concat([_table(), _table().assign(protocol="stp3_temavg")], ignore_index=True)
    assert len(report_tables(two)[1]) == 1  # the same under both protocols: shown once
    differ = pd.concat([_table(), _table().assign(protocol="stp3_temavg", n_samples=200.0)], ignore_index=True)
    assert list(report_tables(differ)[1]["protocol"]) == ["uniad_noavg", "stp3_temavg"]
    html = _html_table(bookkeeping)
    assert html.startswith("<div class='tablewrap'>")  # scrolls inside the page, never off it
    assert "<td>224</td>" in html and "<td>0</td>" in html and "0.00</td><td>stay_still" not in html
    assert report_tables(_table()[["protocol", "method", *METRIC_COLUMNS]])[1] is None

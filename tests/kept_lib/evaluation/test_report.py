import numpy as np
from pyquaternion import Quaternion

from kept_lib.evaluation.report import project_to_image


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

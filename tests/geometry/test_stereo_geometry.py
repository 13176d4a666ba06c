"""Round trips of the stereo geometry on synthetic cameras."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.calibration import StereoCalibration
from protocol.pose import rotvec_to_matrix
from tracking.geometry import StereoGeometry


@pytest.fixture(scope="module")
def geometry() -> StereoGeometry:
    calib = StereoCalibration(
        K1=[[1830.0, 0, 955.0], [0, 1828.0, 545.0], [0, 0, 1]],
        D1=[-0.08, 0.03, 0.0005, -0.0003, 0.0],
        K2=[[1834.0, 0, 962.0], [0, 1831.0, 538.0], [0, 0, 1]],
        D2=[-0.07, 0.02, -0.0004, 0.0002, 0.0],
        R=rotvec_to_matrix(np.array([0.004, -0.012, 0.002])),
        T=[-4.6, 0.08, 0.05],
        image_size=(1920, 1080),
    )
    return StereoGeometry(calib)


@pytest.fixture(scope="module")
def points_cam() -> np.ndarray:
    return np.random.default_rng(0).uniform([-40, -22, 80], [40, 22, 125], size=(200, 3))


def test_triangulating_projections_recovers_the_points(geometry, points_cam) -> None:
    left, right = geometry.project(points_cam)
    assert np.abs(geometry.triangulate(left, right) - points_cam).max() < 1e-6


def test_rectified_views_share_rows_and_match_rectified_points(geometry, points_cam) -> None:
    left, right = geometry.project(points_cam)
    left_rect, right_rect = geometry.project_rectified(points_cam)
    assert np.abs(geometry.rectify_points(left, "left") - left_rect).max() < 1e-6
    assert np.abs(geometry.rectify_points(right, "right") - right_rect).max() < 1e-6
    assert geometry.epipolar_residual_px(left_rect, right_rect).max() < 1e-6
    assert np.all(left_rect[:, 0] > right_rect[:, 0])  # positive disparity in front of the rig


def test_unrectify_inverts_rectify(geometry, points_cam) -> None:
    left, right = geometry.project(points_cam)
    for side, pts in (("left", left), ("right", right)):
        back = geometry.unrectify_points(geometry.rectify_points(pts, side), side)
        assert np.abs(back - pts).max() < 1e-5


def test_disparity_to_depth_follows_f_b_over_d(geometry) -> None:
    cx, cy = geometry.principal_point
    pts = geometry.disparity_to_points(np.array([[cx, cy]]), np.array([geometry.focal_px * 0.046]))
    rect = geometry.camera_to_rect(pts)[0]
    assert rect[2] == pytest.approx(geometry.baseline_mm / 0.046)
    assert abs(rect[0]) < 1e-9 and abs(rect[1]) < 1e-9
    assert np.isnan(geometry.disparity_to_points(np.array([[cx, cy]]), np.array([0.0]))).all()


def test_rectified_image_puts_a_point_where_the_maps_say(geometry) -> None:
    point = np.array([[5.0, -3.0, 100.0]])
    left, _ = geometry.project(point)
    image = np.zeros((1080, 1920), np.float32)
    x, y = left[0]
    yy, xx = np.mgrid[0:1080, 0:1920]
    image[:] = np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 2.0**2))
    rect = geometry.rectify_image(image, "left")
    (expect,) = geometry.rectify_points(left, "left")
    win = rect[int(expect[1]) - 8 : int(expect[1]) + 9, int(expect[0]) - 8 : int(expect[0]) + 9]
    gy, gx = np.mgrid[0 : win.shape[0], 0 : win.shape[1]]
    centroid = np.array([(gx * win).sum(), (gy * win).sum()]) / win.sum()
    centroid += [int(expect[0]) - 8, int(expect[1]) - 8]
    assert np.abs(centroid - expect).max() < 0.1


def test_bad_point_shapes_are_refused(geometry) -> None:
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        geometry.rectify_points(np.zeros((3, 3)))

"""The simulated world renders what its ground truth says, deterministically, with real degradations."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mocks.world import LightConfig, MaskConfig, StereoWorld, WorldConfig, paper_scope_calibration
from protocol.pose import Pose
from tracking.geometry import StereoGeometry

# Flat lighting: shading across a dot would bias its centroid, which is not what these tests measure.
FLAT_LIGHT = LightConfig(ambient=1.0, specular=0.0, falloff=False)
CLEAN = {"noise_sigma": 0.0, "vignetting": 0.0, "blur": False, "light": FLAT_LIGHT}
DOTS_UV_MM = [(0.0, 0.0), (-14.0, 9.0), (17.0, -6.0), (6.0, 12.0)]


def _dot_centroid(image: np.ndarray, guess_px: np.ndarray, half: int = 16) -> np.ndarray:
    """Darkness-weighted centroid of a dark dot on a bright, smooth background."""
    x0, y0 = np.round(guess_px).astype(int) - half
    win = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)[y0 : y0 + 2 * half + 1, x0 : x0 + 2 * half + 1]
    win = win.astype(float)
    # Background: a plane fitted to the window's border, so smooth shading does not bias the centroid.
    yy, xx = np.mgrid[: win.shape[0], : win.shape[1]]
    border = (xx < 3) | (yy < 3) | (xx > win.shape[1] - 4) | (yy > win.shape[0] - 4)
    A = np.column_stack([xx[border], yy[border], np.ones(border.sum())])
    coef, *_ = np.linalg.lstsq(A, win[border], rcond=None)
    bg = coef[0] * xx + coef[1] * yy + coef[2]
    dark = np.clip(bg - win, 0, None)
    dark[dark < 0.2 * dark.max()] = 0
    return np.array([(dark * xx).sum(), (dark * yy).sum()]) / dark.sum() + [x0, y0]


@pytest.fixture(scope="module")
def dotted() -> StereoWorld:
    return StereoWorld(WorldConfig(phantom="print3d", seed=3, dots_uv_mm=DOTS_UV_MM, **CLEAN))


def test_scope_matches_the_paper() -> None:
    cal = paper_scope_calibration()
    K = np.asarray(cal.K1)
    assert cal.image_size == (1920, 1080)
    assert 100 < 1920 / K[0, 0] * 100 < 110 and 55 < 1080 / K[1, 1] * 100 < 65
    assert 4.0 <= cal.baseline_mm <= 5.0
    assert cal.K1 != cal.K2 and not np.allclose(cal.R, np.eye(3))


def test_hidden_truth_is_oblique_and_puts_target_at_centre(dotted: StereoWorld) -> None:
    R = dotted.truth.T_robot_cam[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) > 0
    assert np.max(np.abs(R)) < 0.95  # no camera axis is aligned with a robot axis
    assert R[2, 2] < -0.3  # the optical axis points down
    target = dotted.target_cam_mm(dotted.home_pose)
    assert 95 < target[2] < 105
    left, _ = StereoGeometry(dotted.calibration).project(target[None])
    assert np.linalg.norm(left[0] - [960, 540]) < 40


def test_surface_dots_render_where_the_geometry_projects_them(dotted: StereoWorld) -> None:
    geo = StereoGeometry(dotted.calibration)
    pose = dotted.home_pose.with_position(dotted.home_pose.position + np.array([3.0, -4.0, 2.0]))
    left_img, right_img = dotted.render_static(pose)
    truth = dotted.surface_points_cam(pose, np.array(DOTS_UV_MM))
    exp_left, exp_right = geo.project(truth)
    for k in range(len(DOTS_UV_MM)):
        assert np.linalg.norm(_dot_centroid(left_img, exp_left[k]) - exp_left[k]) < 0.3
        assert np.linalg.norm(_dot_centroid(right_img, exp_right[k]) - exp_right[k]) < 0.3


def test_disparity_follows_the_relief() -> None:
    plain = StereoWorld(WorldConfig(phantom="print3d", seed=3, **CLEAN))
    gu, gv = np.meshgrid(np.linspace(-25, 25, 51), np.linspace(-12, 12, 25))
    grid = np.column_stack([gu.ravel(), gv.ravel()])
    h = plain.phantom.height_at(grid)
    uv = grid[[np.argmax(h), np.argmin(h)]]
    world = StereoWorld(
        WorldConfig(phantom="print3d", seed=3, dots_uv_mm=[tuple(p) for p in uv], **CLEAN)
    )
    heights = world.phantom.height_at(uv)
    assert heights[0] > 1.5 and heights[0] - heights[1] > 2.0
    geo = StereoGeometry(world.calibration)
    pose = world.home_pose
    left_img, right_img = world.render_static(pose)
    truth = world.surface_points_cam(pose, uv)
    exp_left, exp_right = geo.project(truth)
    found_l = np.array([_dot_centroid(left_img, p) for p in exp_left])
    found_r = np.array([_dot_centroid(right_img, p) for p in exp_right])
    xyz = geo.triangulate(found_l, found_r)
    # 1 px of disparity is ~1.1 mm of depth here; the dots' centroids on shaded slopes are good to ~0.2 px.
    assert np.all(np.linalg.norm(xyz - truth, axis=1) < 0.5)
    # The measured height difference between the two dots is the relief's, along the plate normal.
    normal = world.T_cam_phantom(pose)[:3, 2]
    flat = truth - np.outer(heights, normal)
    assert np.dot(xyz[0] - flat[0], normal) == pytest.approx(heights[0], abs=0.5)
    assert np.dot(xyz[0] - xyz[1], normal) - np.dot(flat[0] - flat[1], normal) == pytest.approx(
        heights[0] - heights[1], abs=0.6
    )


def test_checkerboard_corners_match_the_truth() -> None:
    world = StereoWorld(WorldConfig(phantom="checkerboard", seed=0, noise_sigma=1.0))
    spec = world.config.checkerboard
    geo = StereoGeometry(world.calibration)
    pose = world.home_pose.with_position(world.home_pose.position + np.array([-5.0, 6.0, 4.0]))
    images = world.render_static(pose)
    expected = geo.project(world.board_corners_cam(pose))
    for image, exp in zip(images, expected, strict=True):
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        ok, corners = cv2.findChessboardCornersSB(
            gray, (spec.cols, spec.rows), flags=cv2.CALIB_CB_ACCURACY
        )
        assert ok
        corners = corners.reshape(-1, 2)
        err = min(
            np.linalg.norm(corners - exp, axis=1).max(),
            np.linalg.norm(corners[::-1] - exp, axis=1).max(),
        )
        assert err < 0.2


def test_same_seed_and_poses_give_identical_images() -> None:
    cfg = WorldConfig(phantom="tissue", seed=5, blur=True)
    a, b = StereoWorld(cfg), StereoWorld(cfg)
    p0 = a.home_pose.position

    def pose_at(t: float) -> Pose:
        return a.home_pose.with_position(p0 + np.array([30.0 * t, -20.0 * t, 10.0 * t]))

    for left_a, left_b in zip(a.render(pose_at, 0.2), b.render(pose_at, 0.2), strict=True):
        assert np.array_equal(left_a, left_b)
    other = StereoWorld(cfg.model_copy(update={"seed": 6})).render(pose_at, 0.2)[0]
    assert np.mean(np.abs(other.astype(int) - a.render(pose_at, 0.2)[0].astype(int))) > 5


def test_auto_exposure_keeps_the_white_print_from_clipping() -> None:
    def clipped(world: StereoWorld) -> float:
        grey = cv2.cvtColor(world.render_static(world.home_pose)[0], cv2.COLOR_BGR2GRAY)
        h, w = grey.shape
        return float(np.mean(grey[h // 3 : 2 * h // 3, w // 3 : 2 * w // 3] >= 250))

    fixed = StereoWorld(WorldConfig(phantom="print3d", seed=0, auto_exposure=False))
    auto = StereoWorld(WorldConfig(phantom="print3d", seed=0))
    assert clipped(fixed) > 0.3  # the white print under the full light burns out ...
    assert clipped(auto) < 0.01  # ... and the locked auto exposure keeps its texture
    tissue = StereoWorld(WorldConfig(phantom="tissue", seed=0))
    assert tissue.exposure_gain == 1.0  # never brighter than the light allows


def test_eyes_exposed_at_different_times_render_each_at_its_own_time() -> None:
    world = StereoWorld(WorldConfig(phantom="tissue", seed=5, blur=True))
    p0 = world.home_pose.position

    def pose_at(t: float) -> Pose:
        return world.home_pose.with_position(p0 + np.array([60.0 * t, 0.0, 0.0]))

    left, right = world.render(pose_at, 0.2, 0.23)  # the right eye 30 ms late
    assert np.array_equal(left, world.render(pose_at, 0.2)[0])
    assert np.array_equal(right, world.render(pose_at, 0.23)[1])
    assert not np.array_equal(right, world.render(pose_at, 0.2)[1])


def test_blur_smears_along_the_projected_motion() -> None:
    world = StereoWorld(
        WorldConfig(
            phantom="print3d",
            seed=3,
            dots_uv_mm=[(0.0, 0.0)],
            noise_sigma=0.0,
            vignetting=0.0,
            relief_scale=0.0,
        )
    )
    geo = StereoGeometry(world.calibration)
    p0 = world.home_pose.position
    velocity = np.array([0.0, 60.0, -30.0])  # mm/s in the robot base

    def pose_at(t: float) -> Pose:
        return world.home_pose.with_position(p0 + velocity * t)

    exp = world.config.exposure_s
    ends = [geo.project(world.target_cam_mm(pose_at(t))[None])[0][0] for t in (-exp / 2, exp / 2)]
    motion = ends[1] - ends[0]
    length = float(np.linalg.norm(motion))
    assert length > 10
    left, _ = world.render(pose_at, 0.0)
    sharp, _ = world.render_static(pose_at(0.0))
    blurred_spread, sharp_spread = (
        _spread(img, 0.5 * (ends[0] + ends[1]), motion) for img in (left, sharp)
    )
    along, across = blurred_spread
    # A uniform smear of length L adds L^2 / 12 to the variance along the motion, nothing across.
    assert along - sharp_spread[0] == pytest.approx(length**2 / 12, rel=0.2)
    assert abs(across - sharp_spread[1]) < 0.15 * sharp_spread[1] + 0.5


def test_blur_follows_each_points_own_motion_when_moving_in_depth() -> None:
    """Moving along the optical axis smears the image radially: opposite sides smear in opposite
    directions, by their own lengths, centred on where each point is at mid-exposure."""
    uv = [(-40.0, 0.0), (40.0, 0.0), (0.0, 22.0)]
    world = StereoWorld(
        WorldConfig(
            phantom="print3d", seed=3, dots_uv_mm=uv, noise_sigma=0.0, vignetting=0.0,
            relief_scale=0.0, light=FLAT_LIGHT,
        )
    )  # fmt: skip
    geo = StereoGeometry(world.calibration)
    p0 = world.home_pose.position
    velocity = world.truth.T_robot_cam[:3, 2] * 150.0  # mm/s away from the lens

    def pose_at(t: float) -> Pose:
        return world.home_pose.with_position(p0 + velocity * t)

    exp = world.config.exposure_s
    start, mid, end = (
        geo.project(world.surface_points_cam(pose_at(t), np.array(uv)))[0]
        for t in (-exp / 2, 0.0, exp / 2)
    )
    motion = end - start
    assert np.dot(motion[0], motion[1]) < 0 and np.linalg.norm(motion[:2], axis=1).min() > 15
    left, _ = world.render(pose_at, 0.0)
    sharp, _ = world.render_static(pose_at(0.0))
    for k in range(len(uv)):
        length = float(np.linalg.norm(motion[k]))
        (along, across), (sharp_along, sharp_across) = (
            _spread(img, mid[k], motion[k]) for img in (left, sharp)
        )
        assert along - sharp_along == pytest.approx(length**2 / 12, rel=0.2, abs=0.5)
        assert abs(across - sharp_across) < 0.1 * sharp_across + 0.5
        assert np.linalg.norm(_dot_centroid(left, mid[k], half=24) - mid[k]) < 0.5


def _spread(image: np.ndarray, centre: np.ndarray, direction: np.ndarray) -> tuple[float, float]:
    """Darkness variance (px^2) of the dot along and across `direction`."""
    half = 30
    x0, y0 = np.round(centre).astype(int) - half
    win = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)[
        y0 : y0 + 2 * half + 1, x0 : x0 + 2 * half + 1
    ].astype(float)
    dark = np.clip(np.percentile(win, 90) - win, 0, None)
    dark[dark < 0.15 * dark.max()] = 0  # ignore the plate's faint layer lines
    yy, xx = np.mgrid[: win.shape[0], : win.shape[1]]
    pts = np.column_stack([xx.ravel(), yy.ravel()]).astype(float)
    w = dark.ravel() / dark.sum()
    mean = w @ pts
    d = direction / np.linalg.norm(direction)
    n = np.array([-d[1], d[0]])
    rel = pts - mean
    return float(w @ (rel @ d) ** 2), float(w @ (rel @ n) ** 2)


def test_mask_blacks_out_exactly_its_region() -> None:
    poly = [(900.0, 400.0), (1100.0, 420.0), (1000.0, 650.0)]
    world = StereoWorld(
        WorldConfig(phantom="tissue", seed=1, mask=MaskConfig(border_px=40, polygon_px=poly))
    )
    left, right = world.render_static(world.home_pose)
    inside = np.zeros(left.shape[:2], np.uint8)
    cv2.fillPoly(inside, [np.array(poly, np.int32)], 1)
    for img in (left, right):
        assert (
            not img[:40].any()
            and not img[-40:].any()
            and not img[:, :40].any()
            and not img[:, -40:].any()
        )
        assert not img[inside.astype(bool)].any()
        visible = img[60:-60, 60:-60].max(axis=2)
        assert (visible > 0).mean() > 0.95

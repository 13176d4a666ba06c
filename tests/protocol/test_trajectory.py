"""Properties of the randomized trajectory generator."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from protocol.plan import ExperimentPlan
from protocol.pose import Pose, rotvec_to_matrix
from protocol.trajectory import (
    STAGE_AXES,
    TrajectorySpec,
    _waypoints_1d,
    as_rotation,
    generate_trajectory,
)  # fmt: skip

CENTRE = (400.0, 0.0, 300.0)


def _eroded(mask: np.ndarray, n: int) -> np.ndarray:
    """Samples that are in the mask along with their n neighbours on each side."""
    out = mask.copy()
    for k in range(1, n + 1):
        out[k:] &= mask[:-k]
        out[:-k] &= mask[k:]
    return out


@settings(max_examples=12, deadline=None)
@given(
    stage=st.sampled_from(["z", "xy", "xyz"]),
    speed=st.sampled_from([10.0, 30.0, 50.0, 80.0]),
    seed=st.integers(0, 10_000),
)
@example(stage="z", speed=10.0, seed=1410)  # a first stroke of 0.002 mm: the path stood still
def test_inside_box_constant_speed_and_bounded_acceleration(
    stage: str, speed: float, seed: int
) -> None:
    spec = TrajectorySpec(
        stage=stage, speed_mm_s=speed, duration_s=8.0, centre_mm=CENTRE, seed=seed
    )
    traj = generate_trajectory(spec, rate_hz=250.0)
    lo = np.asarray(CENTRE) - np.asarray(spec.box_mm) / 2
    hi = np.asarray(CENTRE) + np.asarray(spec.box_mm) / 2
    assert np.all(traj.position_mm >= lo - 1e-9) and np.all(traj.position_mm <= hi + 1e-9)

    still = [a for a in range(3) if a not in STAGE_AXES[stage]]
    assert np.all(traj.position_mm[:, still] == np.asarray(CENTRE)[still])

    speed_now = np.linalg.norm(traj.velocity_mm_s(), axis=1)
    cruise = _eroded(traj.cruise, 2)
    assert cruise.mean() > 0.5
    assert np.allclose(speed_now[cruise], speed, rtol=0.02)
    assert speed_now.max() < speed * 1.02

    # Acceleration from a smoothed second difference stays within the limit (10 % for sampling).
    acc = np.linalg.norm(np.diff(traj.position_mm, 2, axis=0), axis=1) * 250.0**2
    assert np.percentile(acc, 99.5) < 1.1 * spec.max_accel_mm_s2

    assert traj.duration_s == pytest.approx(8.0)
    assert np.allclose(traj.position_mm[0], CENTRE)
    # Starts and ends at rest: the first and last steps are no longer than accelerating from 0 allows.
    dt = 1 / 250.0
    steps = np.linalg.norm(np.diff(traj.position_mm, axis=0), axis=1)
    assert steps[0] <= 0.5 * spec.max_accel_mm_s2 * dt**2 * 1.05 + 1e-9
    assert steps[-1] <= 0.5 * spec.max_accel_mm_s2 * dt**2 * 1.05 + 1e-6


@pytest.mark.parametrize("seed", range(6))
def test_every_z_stroke_but_the_last_spans_half_the_box(seed: int) -> None:
    """Long strokes, the first one from the centre too, so most of a Z run is at cruise speed."""
    traj = generate_trajectory(TrajectorySpec(stage="z", speed_mm_s=50.0, seed=seed))
    z = traj.position_mm[:, 2] - traj.position_mm[0, 2]
    dz = np.diff(z)
    moving = np.abs(dz) > 1e-9
    direction = np.sign(dz[moving])
    turns = np.flatnonzero(np.diff(direction) != 0)
    stops = np.concatenate([[0.0], z[moving.nonzero()[0][turns] + 1], [z[-1]]])
    strokes = np.abs(np.diff(stops))
    assert len(strokes) >= 3
    assert strokes[:-1].min() >= 15.0 - 0.05  # stops fall between samples at 250 Hz


def test_same_seed_same_path_and_different_seeds_differ() -> None:
    a = generate_trajectory(TrajectorySpec(stage="xyz", speed_mm_s=40, duration_s=5, seed=3))
    b = generate_trajectory(TrajectorySpec(stage="xyz", speed_mm_s=40, duration_s=5, seed=3))
    c = generate_trajectory(TrajectorySpec(stage="xyz", speed_mm_s=40, duration_s=5, seed=4))
    assert np.array_equal(a.position_mm, b.position_mm)
    assert np.abs(a.position_mm - c.position_mm).max() > 5.0


def test_the_plans_three_repetitions_are_unique_paths() -> None:
    plan = ExperimentPlan(duration_s=4.0, seed=7)
    specs = [plan.trajectory_spec("xy", 20.0, rep, CENTRE) for rep in range(3)]
    paths = [generate_trajectory(spec).position_mm for spec in specs]
    for i in range(3):
        for j in range(i + 1, 3):
            assert np.abs(paths[i] - paths[j]).max() > 5.0


def test_sampling_at_any_rate_gives_the_same_path() -> None:
    spec = TrajectorySpec(stage="xyz", speed_mm_s=60, duration_s=3, seed=1)
    fine = generate_trajectory(spec, rate_hz=1000.0)
    coarse = generate_trajectory(spec, rate_hz=30.0)
    assert len(coarse.t_s) == 91
    assert np.abs(fine.position_at(coarse.t_s) - coarse.position_mm).max() < 1e-3
    assert np.abs(fine.resample(30.0).position_mm - coarse.position_mm).max() < 1e-3


def test_impossible_speed_for_the_box_is_a_clear_error() -> None:
    spec = TrajectorySpec(stage="xy", speed_mm_s=400, box_mm=(5, 5, 5), max_accel_mm_s2=500, seed=0)
    with pytest.raises(ValueError, match="lower the speed"):
        generate_trajectory(spec)


def test_pose_at_moves_the_home_pose_by_the_path_and_keeps_its_orientation() -> None:
    traj = generate_trajectory(TrajectorySpec(stage="xyz", speed_mm_s=50.0, seed=4))
    home = Pose.from_position(np.array(CENTRE), (0.0, 1.0, 0.0, 0.0))
    for t_s in (0.0, 7.3, traj.duration_s, traj.duration_s + 5.0):
        pose = traj.pose_at(home, t_s)
        assert np.allclose(pose.position, np.array(CENTRE) + traj.position_at(t_s))
        assert pose.quat_wxyz == home.quat_wxyz
    assert not np.allclose(traj.pose_at(home, 7.3).position, home.position)


R_ROBOT_CAM = ((0.0, -1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, -1.0))  # looking down


def test_a_camera_z_stage_moves_along_the_optical_axis_inside_the_cube() -> None:
    R = np.array(R_ROBOT_CAM) @ rotvec_to_matrix(np.array([0.3, -0.5, 0.2]))  # a tilted scope
    R_tuple = as_rotation(R)
    spec = TrajectorySpec(stage="z", speed_mm_s=40.0, duration_s=5.0, R_robot_cam=R_tuple)
    traj = generate_trajectory(spec, 100.0)
    offset_cam = traj.position_mm @ R  # robot-frame offsets (centre 0) in camera axes
    assert np.abs(offset_cam[:, :2]).max() < 1e-9  # only depth changes
    assert 10.0 < np.ptp(offset_cam[:, 2]) <= 30.0 + 1e-9
    assert np.abs(traj.position_mm[:, 2]).max() < 0.95 * np.abs(offset_cam[:, 2]).max()
    spec_xy = spec.model_copy(update={"stage": "xy"})
    offset_xy = generate_trajectory(spec_xy, 100.0).position_mm @ R
    assert np.abs(offset_xy[:, 2]).max() < 1e-9 and np.abs(offset_xy).max() <= 15.0 + 1e-9


def test_the_stage_rotation_must_be_a_rotation() -> None:
    with pytest.raises(ValueError, match="rotation matrix"):
        TrajectorySpec(R_robot_cam=((2.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)))
    with pytest.raises(ValueError, match="rotation matrix"):
        TrajectorySpec(R_robot_cam=((-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)))


@pytest.mark.parametrize(
    "box_mm", [(30, 30, 0), (30, 30, -30), (0, 30, 30), (30, float("nan"), 30)]
)
def test_a_box_side_that_is_not_positive_is_refused(box_mm: tuple[float, float, float]) -> None:
    """A flat box made a Z path loop without end, a negative one a one-sided stroke."""
    with pytest.raises(ValueError, match="box_mm"):
        TrajectorySpec(stage="z", box_mm=box_mm)
    with pytest.raises(ValueError, match="box_mm"):
        ExperimentPlan(box_mm=box_mm)


def test_z_stops_that_cannot_make_progress_are_an_error_naming_the_path() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="z path at 50 mm/s"):
        _waypoints_1d(rng, 0.0, 100.0, "z path at 50 mm/s")
    with pytest.raises(ValueError, match="too small"):
        _waypoints_1d(rng, 1e-6, 3000.0, "z path")
    spec = TrajectorySpec.model_construct(
        **{**TrajectorySpec(stage="z").__dict__, "box_mm": (30.0, 30.0, 0.0)}
    )
    with pytest.raises(ValueError, match=r"z path at 50 mm/s in box \(30.0, 30.0, 0.0\)"):
        generate_trajectory(spec)


@pytest.mark.parametrize("speed", [50.0, 80.0])
def test_z_reversals_ramp_at_nine_tenths_of_the_limit_at_the_same_cruise_speed(
    speed: float,
) -> None:
    """Reversals at exactly max_accel_mm_s2 left the motion guard only its 5 % tolerance."""
    spec = TrajectorySpec(stage="z", speed_mm_s=speed, duration_s=10.0, seed=2)
    traj = generate_trajectory(spec, rate_hz=250.0)
    acc = np.abs(np.diff(traj.position_mm[:, 2], 2)) * 250.0**2
    assert acc.max() <= 0.9 * spec.max_accel_mm_s2 * 1.001
    assert acc.max() >= 0.85 * spec.max_accel_mm_s2  # the ramps do reach it
    cruise = _eroded(traj.cruise, 2)
    assert cruise.mean() > 0.6
    assert np.allclose(np.abs(np.gradient(traj.position_mm[:, 2], traj.t_s))[cruise], speed)

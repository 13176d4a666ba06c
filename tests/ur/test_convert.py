"""UR pose vectors (m, rotation vector) <-> protocol Poses (mm, quaternion)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.ur import pose_from_ur, pose_to_ur
from protocol.pose import Pose, quat_to_matrix


def test_tool_down_pose_converts_to_mm_and_quaternion() -> None:
    pose = pose_from_ur([0.4, -0.05, 0.3, np.pi, 0.0, 0.0])
    assert pose.position_mm == pytest.approx((400.0, -50.0, 300.0))
    # 180 degrees about x: w = 0, x = +-1
    assert abs(pose.quat_wxyz[1]) == pytest.approx(1.0)
    assert pose.quat_wxyz[0] == pytest.approx(0.0, abs=1e-12)


def test_small_rotation_about_z() -> None:
    pose = pose_from_ur([0.0, 0.0, 0.0, 0.0, 0.0, 0.2])
    expected = np.array([np.cos(0.1), 0.0, 0.0, np.sin(0.1)])
    assert np.allclose(pose.quat_wxyz, expected)


def test_rejects_malformed_vectors() -> None:
    with pytest.raises(ValueError):
        pose_from_ur([0.1, 0.2, 0.3])
    with pytest.raises(ValueError):
        pose_from_ur([0.1, 0.2, float("nan"), 0, 0, 0])


unit = st.floats(-1.0, 1.0, allow_nan=False)


@given(
    st.tuples(st.floats(-900, 900), st.floats(-900, 900), st.floats(-900, 900)),
    st.tuples(unit, unit, unit, unit).filter(lambda q: np.linalg.norm(q) > 0.1),
)
def test_round_trip_preserves_the_transform(p: tuple[float, ...], q: tuple[float, ...]) -> None:
    q_unit = np.asarray(q) / np.linalg.norm(q)
    pose = Pose(p, tuple(q_unit))  # type: ignore[arg-type]
    vec = pose_to_ur(pose)
    assert np.allclose(vec[:3], np.asarray(p) / 1000.0)
    assert np.linalg.norm(vec[3:]) <= np.pi + 1e-9
    back = pose_from_ur(vec)
    assert np.allclose(back.position, p, atol=1e-9)
    assert np.allclose(
        quat_to_matrix(np.asarray(back.quat_wxyz)), quat_to_matrix(q_unit), atol=1e-8
    )

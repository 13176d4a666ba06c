"""Fixtures for the capture tests."""

from __future__ import annotations

import pytest

from capture.standins import CENTRE_MM
from protocol.trajectory import Trajectory, TrajectorySpec, generate_trajectory


@pytest.fixture
def xyz_trajectory() -> Trajectory:
    spec = TrajectorySpec(
        stage="xyz", speed_mm_s=40.0, duration_s=4.0, centre_mm=tuple(CENTRE_MM), seed=3
    )
    return generate_trajectory(spec, rate_hz=250.0)

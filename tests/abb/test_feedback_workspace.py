"""EGM feedback that leaves the safety workspace ends the run and the robot holds."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from drivers.abb import AbbRobot
from protocol.pose import Pose
from protocol.rig import RobotConfig, SafetyLimits
from protocol.trajectory import TrajectorySpec, generate_trajectory

pytestmark = pytest.mark.network
HOME = Pose((400.0, 0.0, 300.0), (0.0, 0.0, 1.0, 0.0))


class _ReportedHigher:
    """Wraps the EGM client: from the `after`-th datagram on, the reported TCP is `dz_mm`
    higher than the arm's."""

    def __init__(self, egm: object, after: int, dz_mm: float) -> None:
        self.inner, self.after, self.dz_mm, self.reads = egm, after, dz_mm, 0

    def __getattr__(self, name: str) -> object:
        return getattr(self.inner, name)

    def receive(self, timeout_s: float):
        fb = self.inner.receive(timeout_s)  # type: ignore[attr-defined]
        if fb is None:
            return None
        self.reads += 1
        if self.reads < self.after:
            return fb
        lifted = fb.pose.with_position(fb.pose.position + np.array([0.0, 0.0, self.dz_mm]))
        return dataclasses.replace(fb, pose=lifted)


def test_feedback_outside_the_workspace_aborts_and_the_robot_holds(ctl, egm_port) -> None:
    config = RobotConfig(
        host="127.0.0.1", rws_port=ctl.rws_port, egm_port=egm_port, feedback_timeout_s=0.5
    )
    robot = AbbRobot(config, SafetyLimits())
    robot.connect()
    try:
        robot.move_to(HOME, 100.0)
        spec = TrajectorySpec(stage="xyz", speed_mm_s=50.0, duration_s=2.0, centre_mm=(400, 0, 300))
        probe = _ReportedHigher(robot._egm, after=250, dz_mm=300.0)
        robot._egm = probe  # type: ignore[assignment]
        try:
            log = robot.follow(generate_trajectory(spec))
        finally:
            robot._egm = probe.inner  # type: ignore[assignment]
        assert log.aborted and "left the safety workspace" in log.abort_reason, log.abort_reason
        assert log.positions_mm()[0][-1] - log.t_start_s < 1.0  # ended at the first such sample
        p0 = ctl.actual_pose_at(time.monotonic()).position
        time.sleep(0.3)
        assert np.linalg.norm(ctl.actual_pose_at(time.monotonic()).position - p0) < 0.05
    finally:
        robot.close()

"""A mock UR controller speaking RTDE, the dashboard and the script port, for ur_rtde clients."""

from mocks.ur.controller import MockURController
from mocks.ur.history import ActualPoseHistory
from mocks.ur.motion import ArmLimits

__all__ = ["ActualPoseHistory", "ArmLimits", "MockURController"]

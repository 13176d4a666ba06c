"""What the calibration routines need from a robot and a stereo camera (structural, any driver fits)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from protocol.pose import Pose
from protocol.records import StereoFrame


@runtime_checkable
class MovingRobot(Protocol):
    """A robot that moves to a pose (blocking, through its safety guard) and reports where it is."""

    def move_to(self, pose: Pose, speed_mm_s: float) -> None: ...

    def current_pose(self) -> Pose: ...


@runtime_checkable
class StereoSource(Protocol):
    """A stereo camera that hands out the next synchronised raw pair."""

    def grab(self) -> StereoFrame: ...

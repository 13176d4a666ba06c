"""Universal Robots arms over RTDE (ur_rtde): `URRobot(config, limits)` implements drivers.robot.Robot."""

from drivers.ur.convert import pose_from_ur, pose_to_ur
from drivers.ur.robot import URRobot

__all__ = ["URRobot", "pose_from_ur", "pose_to_ur"]

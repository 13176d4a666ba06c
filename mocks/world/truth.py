"""The simulator's hidden truth: where the camera is in the robot base and how the phantom is mounted.

Code under test must never read these; they exist so tests can check what a calibration recovers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.pose import Pose, rotvec_to_matrix

HOME_POSITION_MM = (400.0, 0.0, 300.0)
TOOL_DOWN_QUAT_WXYZ = (0.0, 0.0, 1.0, 0.0)  # 180 deg about robot y: flange z points down


def _rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


@dataclass(frozen=True)
class WorldTruth:
    """Fixed transforms (4x4, mm): camera->robot base and phantom->flange."""

    T_robot_cam: np.ndarray
    T_flange_phantom: np.ndarray


def default_truth(working_distance_mm: float = 100.0) -> WorldTruth:
    """The default rig: the phantom hangs on a bracket 120 mm below the flange, its surface facing
    +x and tilted 30 deg up; the scope looks down at it from ~100 mm, rolled about its axis.
    """
    home = Pose(HOME_POSITION_MM, TOOL_DOWN_QUAT_WXYZ).matrix()
    rz = rotvec_to_matrix(np.array([0.0, 0.0, np.deg2rad(15.0)]))
    ry = rotvec_to_matrix(np.array([0.0, np.deg2rad(60.0), 0.0]))
    T_robot_phantom = _rt(rz @ ry, home[:3, 3] + np.array([-10.0, 0.0, -120.0]))
    # Seen from the camera: the surface faces the lens with a slight tilt and an in-plane roll.
    R_cam_phantom = rotvec_to_matrix(np.array([np.pi, 0.0, 0.0])) @ rotvec_to_matrix(
        np.array([0.07, -0.05, 0.4])
    )
    T_cam_phantom = _rt(R_cam_phantom, np.array([0.0, 0.0, working_distance_mm]))
    T_robot_cam = T_robot_phantom @ np.linalg.inv(T_cam_phantom)
    T_flange_phantom = np.linalg.inv(home) @ T_robot_phantom
    return WorldTruth(T_robot_cam=T_robot_cam, T_flange_phantom=T_flange_phantom)


def home_pose() -> Pose:
    """The robot home flange pose: (400, 0, 300) mm, tool pointing down."""
    return Pose(HOME_POSITION_MM, TOOL_DOWN_QUAT_WXYZ)

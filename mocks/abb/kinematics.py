"""IRB-120 kinematics (geometry of ABB's published model) and EGM's servo law, for the mock controller.

Joint angles are radians here; the RWS/EGM boundary converts to degrees. The servo follows ABB's
EGM description: speed = Kp (q_ref - q) + speed_ref, low-pass filtered, ramped in, limited in its
per-cycle change (MaxSpeedDeviation) and by the joint speed and position limits.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protocol.pose import Pose, matrix_to_rotvec

# Joint origins (mm) in the previous joint's frame and joint axes, from the IRB-120 model.
_ORIGINS_MM = np.array(
    [[0, 0, 0], [0, 0, 290], [0, 0, 270], [0, 0, 70], [302, 0, 0], [72, 0, 0]], dtype=float
)
_AXES = np.array([[0, 0, 1], [0, 1, 0], [0, 1, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0]], dtype=float)
_TOOL0 = np.array(
    [[0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1]], dtype=float
)  # +90 deg y

JOINT_MIN_RAD = np.deg2rad([-165.0, -110.0, -110.0, -160.0, -120.0, -400.0])
JOINT_MAX_RAD = np.deg2rad([165.0, 110.0, 70.0, 160.0, 120.0, 400.0])
JOINT_SPEED_MAX_RAD_S = np.deg2rad([250.0, 250.0, 250.0, 320.0, 320.0, 420.0])


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    x, y, z = axis
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + s * K + (1 - c) * (K @ K)


class IkError(ValueError):
    """The pose has no solution inside the joint limits near the seed."""


def forward(q_rad: np.ndarray) -> np.ndarray:
    """4x4 transform of tool0 in the base frame (mm) for joint angles `q_rad`."""
    T = np.eye(4)
    for origin, axis, angle in zip(_ORIGINS_MM, _AXES, q_rad, strict=True):
        step = np.eye(4)
        step[:3, :3] = _axis_rotation(axis, float(angle))
        step[:3, 3] = origin
        T = T @ step
    return T @ _TOOL0


def forward_pose(q_rad: np.ndarray) -> Pose:
    """tool0 pose for joint angles `q_rad`."""
    return Pose.from_matrix(forward(q_rad))


def jacobian(q_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Geometric Jacobian (6x6: mm/rad over rad/rad, base frame) and the tool0 transform."""
    T = np.eye(4)
    positions, axes = [], []
    for origin, axis, angle in zip(_ORIGINS_MM, _AXES, q_rad, strict=True):
        step = np.eye(4)
        step[:3, :3] = _axis_rotation(axis, float(angle))
        step[:3, 3] = origin
        T = T @ step
        positions.append(T[:3, 3].copy())
        axes.append(T[:3, :3] @ axis)
    T_tool = T @ _TOOL0
    J = np.zeros((6, 6))
    for i, (p_i, z_i) in enumerate(zip(positions, axes, strict=True)):
        J[:3, i] = np.cross(z_i, T_tool[:3, 3] - p_i)
        J[3:, i] = z_i
    return J, T_tool


def pose_error(T_target: np.ndarray, T_actual: np.ndarray) -> np.ndarray:
    """(dx, dy, dz mm, rotation vector rad) taking `T_actual` to `T_target`, base frame."""
    dp = T_target[:3, 3] - T_actual[:3, 3]
    dr = matrix_to_rotvec(T_target[:3, :3] @ T_actual[:3, :3].T)
    return np.concatenate([dp, dr])


def inverse(
    T_target: np.ndarray, seed_rad: np.ndarray, tol_mm: float = 1e-4, max_iter: int = 50
) -> np.ndarray:
    """Joint angles reaching `T_target` nearest the seed (damped least squares); IkError if none."""
    q = np.asarray(seed_rad, dtype=float).copy()
    weight = np.array([1, 1, 1, 100, 100, 100], dtype=float)  # 1 rad ~ 100 mm
    for _ in range(max_iter):
        J, T = jacobian(q)
        err = pose_error(T_target, T)
        if np.linalg.norm(err[:3]) < tol_mm and np.linalg.norm(err[3:]) < tol_mm * 1e-2:
            if np.any(q < JOINT_MIN_RAD - 1e-9) or np.any(q > JOINT_MAX_RAD + 1e-9):
                raise IkError("the solution violates the joint limits")
            return q
        Jw = J * weight[:, None]
        ew = err * weight
        q = q + Jw.T @ np.linalg.solve(Jw @ Jw.T + 1e-6 * np.eye(6), ew)
    raise IkError("no inverse kinematics solution (target unreachable)")


def joint_speed_for(q_rad: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Joint speeds (rad/s) giving the TCP twist (mm/s, rad/s) at `q_rad`."""
    J, _ = jacobian(q_rad)
    return np.linalg.lstsq(J, twist, rcond=1e-6)[0]


def confdata(q_rad: np.ndarray) -> tuple[int, int, int, int]:
    """ABB confdata cf1, cf4, cf6, cfx: quarter-turn indices of J1, J4, J6 (cfx left 0)."""
    quarter = np.floor(q_rad[[0, 3, 5]] / (np.pi / 2)).astype(int)
    return int(quarter[0]), int(quarter[1]), int(quarter[2]), 0


@dataclass
class ServoProfile:
    """EGM motion profile (MOC 'External Motion Interface Data') and activation arguments."""

    kp: float = 5.0
    lp_bandwidth_hz: float = 20.0
    ramp_time_s: float = 0.5
    max_speed_deviation_deg_s: float = 1000.0


@dataclass
class EgmServo:
    """EGM position guidance: one call of `step` is one controller cycle."""

    profile: ServoProfile = field(default_factory=ServoProfile)
    qdot_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(6))
    t_active_s: float = 0.0

    def step(
        self, q_rad: np.ndarray, q_ref_rad: np.ndarray, qdot_ref_rad_s: np.ndarray, dt_s: float
    ) -> np.ndarray:
        """Advance by `dt_s` toward the reference and return the new joint angles."""
        self.t_active_s += dt_s
        ramp = min(1.0, self.t_active_s / max(self.profile.ramp_time_s, 1e-9))
        wanted = ramp * (self.profile.kp * (q_ref_rad - q_rad) + qdot_ref_rad_s)
        alpha = 1.0 - np.exp(-2.0 * np.pi * self.profile.lp_bandwidth_hz * dt_s)
        filtered = self.qdot_rad_s + alpha * (wanted - self.qdot_rad_s)
        max_change = np.deg2rad(self.profile.max_speed_deviation_deg_s)  # per cycle
        change = filtered - self.qdot_rad_s
        worst = float(np.max(np.abs(change)))
        if worst > max_change > 0:
            change *= max_change / worst  # one joint limited: all joints scaled
        qdot = self.qdot_rad_s + change
        over = float(np.max(np.abs(qdot) / JOINT_SPEED_MAX_RAD_S))
        if over > 1.0:
            qdot /= over
        q_new = np.clip(q_rad + qdot * dt_s, JOINT_MIN_RAD, JOINT_MAX_RAD)
        self.qdot_rad_s = (q_new - q_rad) / dt_s
        return q_new

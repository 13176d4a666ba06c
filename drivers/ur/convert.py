"""UR pose vectors [x, y, z (m), rx, ry, rz (rotation vector, rad)] to and from protocol Poses (mm)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from protocol.pose import Pose, matrix_to_rotvec, rotvec_to_matrix


def pose_from_ur(vector: Sequence[float]) -> Pose:
    """The Pose (mm, quaternion) of a UR TCP pose vector (m, rotation vector)."""
    v = np.asarray(vector, dtype=float)
    if v.shape != (6,) or not np.all(np.isfinite(v)):
        raise ValueError(f"a UR pose is 6 finite numbers, got {list(vector)!r}")
    T = np.eye(4)
    T[:3, :3] = rotvec_to_matrix(v[3:])
    T[:3, 3] = v[:3] * 1000.0
    return Pose.from_matrix(T)


def pose_to_ur(pose: Pose) -> list[float]:
    """The UR TCP pose vector (m, rotation vector) of a Pose (mm, quaternion)."""
    p = pose.position / 1000.0
    r = matrix_to_rotvec(pose.rotation())
    return [float(x) for x in (*p, *r)]

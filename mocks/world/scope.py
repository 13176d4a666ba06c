"""The simulated stereo laparoscope: intrinsics, distortion and stereo extrinsics like the paper's scope."""

from __future__ import annotations

import numpy as np

from protocol.calibration import StereoCalibration
from protocol.pose import rotvec_to_matrix

IMAGE_SIZE = (1920, 1080)
WORKING_DISTANCE_MM = 100.0
BASELINE_MM = 4.5


def paper_scope_calibration() -> StereoCalibration:
    """A 1920x1080 stereo scope seeing ~105 x 60 mm at 100 mm, 4.5 mm baseline, mild barrel distortion.

    The right camera has slightly different intrinsics and is rotated by a fraction of a degree, so
    rectification is not a no-op; this is the true calibration of the simulated world.
    """
    f_px = 1825.0  # 1920 / 1825 * 100 = 105 mm, 1080 / 1825 * 100 = 59 mm
    K1 = np.array([[f_px, 0.0, 962.3], [0.0, f_px * 1.0008, 537.6], [0.0, 0.0, 1.0]])
    K2 = np.array([[f_px * 1.004, 0.0, 955.8], [0.0, f_px * 1.0049, 542.1], [0.0, 0.0, 1.0]])
    D1 = [-0.085, 0.062, 0.0004, -0.0003, 0.0]
    D2 = [-0.079, 0.055, -0.0002, 0.0005, 0.0]
    R = rotvec_to_matrix(np.deg2rad([0.25, -0.6, 0.15]))
    # The right optical centre sits +x of the left one: T = -R @ C_right.
    C_right = np.array([BASELINE_MM, 0.04, -0.03])
    T = -R @ C_right
    return StereoCalibration(
        K1=K1, D1=D1, K2=K2, D2=D2, R=R, T=T, image_size=IMAGE_SIZE, rms_px=0.0
    )

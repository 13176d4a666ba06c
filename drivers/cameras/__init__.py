"""Stereo cameras: the interface, timestamp pairing, and the V4L2 (OpenCV) grabbers."""

from drivers.cameras.errors import (
    CameraError,
    DeviceMissingError,
    FormatNotSupportedError,
    NoFramesError,
    StereoDriftError,
    StreamEndedError,
)
from drivers.cameras.interface import StereoCamera, iter_frames
from drivers.cameras.pairing import PairingStats, SideFrame, StereoPairer

__all__ = [
    "CameraError",
    "DeviceMissingError",
    "FormatNotSupportedError",
    "NoFramesError",
    "PairingStats",
    "SideFrame",
    "StereoCamera",
    "StereoDriftError",
    "StereoPairer",
    "StreamEndedError",
    "iter_frames",
]

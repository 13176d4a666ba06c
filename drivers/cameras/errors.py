"""Camera errors with messages that say what to check."""

from __future__ import annotations


class CameraError(RuntimeError):
    """Base of every capture failure."""


class DeviceMissingError(CameraError):
    """The device node does not exist or cannot be opened (unplugged, busy, wrong path)."""


class FormatNotSupportedError(CameraError):
    """The device did not accept the requested size, pixel format or frame rate."""


class NoFramesError(CameraError):
    """No frame (or no stereo pair) arrived within the timeout."""


class StereoDriftError(CameraError):
    """Left and right timestamps drifted apart beyond the pairing tolerance."""


class StreamEndedError(CameraError):
    """A finite source (a file, a recording) has delivered its last frame."""

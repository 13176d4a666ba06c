"""Calibration: stereo intrinsics/extrinsics from checkerboard views and the camera-to-robot transform."""

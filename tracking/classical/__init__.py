"""Classical OpenCV backends: pyramidal Lucas-Kanade in time, epipolar ZNCC in stereo."""

from tracking.classical.stereo import EpipolarMatcher
from tracking.classical.temporal import LKTracker

__all__ = ["EpipolarMatcher", "LKTracker"]

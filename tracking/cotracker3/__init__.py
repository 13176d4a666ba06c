"""CoTracker3 (online and offline) re-implemented for the stereotap tracking backends."""

from tracking.cotracker3.offline import CoTracker3Offline

__all__ = ["CoTracker3Offline"]

"""CoTracker3 (online and offline), checkpoint-compatible with the official release.

Modules: ``encoder`` (fnet), ``correlation`` (4D correlation), ``transformer`` (update
transformer), ``model`` (shared refinement loop), ``online`` / ``offline`` (the two models),
``predictor`` (resize, rescale, support grid, thresholds), ``weights`` (download, check,
strict load) and ``backends`` (the project's PointTracker / StereoMatcher adapters).
The backends are imported lazily by ``tracking.backends``.
"""

from tracking.cotracker3.offline import CoTracker3Offline
from tracking.cotracker3.online import CoTracker3Online
from tracking.cotracker3.predictor import OfflinePredictor, OnlinePredictor, Prediction

__all__ = [
    "CoTracker3Offline",
    "CoTracker3Online",
    "OfflinePredictor",
    "OnlinePredictor",
    "Prediction",
]

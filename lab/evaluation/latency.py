"""The session's video-to-robot latency, from the tracked motion against the robot's motion."""

from __future__ import annotations

import numpy as np

from lab.evaluation.run import RunData
from lab.latency import motion_latency

MIN_VALID_FRAMES = 20


def session_latency_s(runs: list[RunData]) -> tuple[float, dict[str, float]]:
    """The median over complete runs of each run's motion estimate, and the per-run estimates.

    No camera-to-robot calibration is involved (the motion is fitted affinely), so the estimate
    cannot trade latency against calibration error. 0.0 when no run has enough tracked frames.
    """
    per_run: dict[str, float] = {}
    for run in runs:
        ok = run.track_valid
        if ok.sum() < MIN_VALID_FRAMES or not run.meta.complete:
            continue
        est = motion_latency(
            run.track_t_s[ok], run.track_position_cam_mm[ok], run.truth_t_s, run.truth_position_mm
        )
        per_run[run.meta.run_id] = est.lag_s
    lat = float(np.median(list(per_run.values()))) if per_run else 0.0
    return lat, per_run

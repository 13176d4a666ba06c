"""Video-to-robot latency: the lag that best explains what the video saw by what the robot did.

Both methods scan candidate lags L and ask how well the reference signal as it was at t - L
(robot positions, or the sync box's LED waveform) explains the video signal at t through an
affine map fitted by least squares (so no camera-to-robot calibration is needed). The best lag
is refined by a parabola through the fit score around the peak, for sub-frame resolution.
A positive lag means the video timestamps are late relative to the reference clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LatencyEstimate:
    """The best lag (s), its fit score (R², 1 is a perfect affine fit), and the scanned curve."""

    lag_s: float
    score: float
    lags_s: np.ndarray
    scores: np.ndarray


def _as_2d(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    return x[:, None] if x.ndim == 1 else x


def _hold(t_ref: np.ndarray, ref: np.ndarray, t: np.ndarray) -> np.ndarray:
    k = np.clip(np.searchsorted(t_ref, t, side="right") - 1, 0, len(t_ref) - 1)
    return ref[k]


def _interp(t_ref: np.ndarray, ref: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, t_ref, ref[:, j]) for j in range(ref.shape[1])], axis=1)


def _r2(y: np.ndarray, x: np.ndarray) -> float:
    design = np.hstack([x, np.ones((len(x), 1))])
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    resid = y - design @ coef
    total = ((y - y.mean(axis=0)) ** 2).sum()
    return float(1.0 - (resid**2).sum() / total) if total > 0 else 0.0


def estimate_lag(
    t_video_s: np.ndarray,
    video: np.ndarray,
    t_ref_s: np.ndarray,
    ref: np.ndarray,
    max_lag_s: float = 0.3,
    step_s: float = 0.001,
    hold: bool = False,
) -> LatencyEstimate:
    """The lag in [-max_lag_s, max_lag_s] at which `ref` (held or interpolated) best fits `video`."""
    t_video_s = np.asarray(t_video_s, dtype=float)
    t_ref_s = np.asarray(t_ref_s, dtype=float)
    y, x_ref = _as_2d(video), _as_2d(ref)
    good = np.all(np.isfinite(y), axis=1)
    t_video_s, y = t_video_s[good], y[good]
    inside = (t_video_s - max_lag_s >= t_ref_s[0]) & (t_video_s + max_lag_s <= t_ref_s[-1])
    if inside.sum() < 3 * (x_ref.shape[1] + 1):
        raise ValueError("too few video samples overlap the reference over the lag range")
    t_video_s, y = t_video_s[inside], y[inside]
    lags = np.arange(-max_lag_s, max_lag_s + 0.5 * step_s, step_s)
    sample = _hold if hold else _interp
    scores = np.array([_r2(y, sample(t_ref_s, x_ref, t_video_s - lag)) for lag in lags])
    k = int(np.argmax(scores))
    lag = float(lags[k])
    if 0 < k < len(lags) - 1:
        a, b, c = scores[k - 1], scores[k], scores[k + 1]
        denom = a - 2 * b + c
        if denom < 0:
            lag += float(0.5 * (a - c) / denom * step_s)
    return LatencyEstimate(lag, float(scores[k]), lags, scores)


def motion_latency(
    t_video_s: np.ndarray,
    video_motion: np.ndarray,
    t_robot_s: np.ndarray,
    robot_position_mm: np.ndarray,
    max_lag_s: float = 0.3,
) -> LatencyEstimate:
    """Latency of video timestamps against robot feedback, from motion seen in the video.

    `video_motion` is any per-frame signal that depends (near) affinely on the robot position:
    tracked 3D positions in the camera frame, or image coordinates of a marker for small motions.
    The robot should move richly (not a pure sinusoid, whose fit repeats every period).
    """
    return estimate_lag(t_video_s, video_motion, t_robot_s, robot_position_mm, max_lag_s)


def led_latency(
    t_video_s: np.ndarray,
    led_brightness: np.ndarray,
    t_edges_s: np.ndarray,
    levels: np.ndarray,
    max_lag_s: float = 0.3,
) -> LatencyEstimate:
    """Latency of video timestamps against the sync box's LED edges (mapped to host time)."""
    return estimate_lag(
        t_video_s, led_brightness, t_edges_s, np.asarray(levels, float), max_lag_s, hold=True
    )

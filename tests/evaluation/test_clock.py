"""The robot log's controller times mapped onto the host clock, against jittered arrival times."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from lab.evaluation.clock import device_times_on_host
from lab.evaluation.metrics import evaluate_run
from lab.evaluation.run import RunData, RunMeta
from protocol.calibration import CameraToRobot
from protocol.pose import Pose
from protocol.records import RobotSample, TrackSample

CAL = CameraToRobot(kind="rigid", T_robot_cam=np.column_stack([np.eye(3), np.zeros(3)]))
RATE_HZ = 250.0


def _arrivals(t_true_s: np.ndarray, seed: int = 0, mean_jitter_s: float = 0.008) -> np.ndarray:
    """Host read times: 0.4 ms of link delay plus a loaded host's exponential scheduling delay;
    a sample queued behind a late one is read after it (10 us later), in order."""
    rng = np.random.default_rng(seed)
    late = t_true_s + 0.0004 + rng.exponential(mean_jitter_s, len(t_true_s))
    step = 1e-5 * np.arange(len(late))
    return np.maximum.accumulate(late - step) + step


def test_the_controllers_stamps_replace_jittered_arrivals() -> None:
    t_true = 100.0 + np.arange(0, 30, 1 / RATE_HZ)  # host time of each pose
    t_device = (t_true - 100.0) * (1 + 40e-6) + 7.0  # its own epoch, 40 ppm fast
    t_host = _arrivals(t_true)
    mapped = device_times_on_host(t_host, t_device)
    assert np.abs(t_host - t_true).mean() > 0.008
    # the link's minimum delay stays in the map (0.4 ms); the jitter is gone
    assert np.abs(mapped - t_true - 0.0004).max() < 0.0005


def test_a_perfect_tracker_scores_zero_on_jittered_robot_feedback() -> None:
    """80 mm/s along x, every frame exact: the truth's arrival jitter alone gave 0.5 mm."""
    t_true = np.arange(0, 10, 1 / RATE_HZ)
    x = 40.0 * (1 - np.cos(2 * t_true))  # up to 80 mm/s
    t_host = _arrivals(t_true, seed=1)
    robot = [
        RobotSample(float(th), float(td) + 3.0, Pose.from_position(np.array([xi, 0.0, 0.0])), k)
        for k, (th, td, xi) in enumerate(zip(t_host, t_true, x, strict=True))
    ]
    t_frames = np.arange(0.5, 9.5, 1 / 30)
    tracks = [
        TrackSample(k, float(t), (float(np.interp(t, t_true, x)), 0.0, 0.0), 9, 9)
        for k, t in enumerate(t_frames)
    ]
    meta = RunMeta("r", "tissue", "xyz", 80.0, "r0", 9, "classical")
    metrics, _ = evaluate_run(RunData.from_samples(meta, tracks, robot), CAL)
    assert metrics.mean_error_mm < 0.05
    on_arrival = RunData.from_samples(
        meta, tracks, [RobotSample(s.t_host_s, s.t_host_s, s.pose, s.seq) for s in robot]
    )
    assert evaluate_run(on_arrival, CAL)[0].mean_error_mm > 0.2


@pytest.mark.parametrize(
    ("t_device", "reason"),
    [
        (np.zeros(500), "not strictly increasing"),
        (np.arange(500) / RATE_HZ * 1.01, "ppm off"),
        (np.full(500, np.nan), "non-finite"),
    ],
)
def test_unmappable_controller_times_keep_the_arrival_times_with_a_warning(
    t_device: np.ndarray, reason: str, caplog: pytest.LogCaptureFixture
) -> None:
    t_host = np.arange(500) / RATE_HZ + 0.001
    with caplog.at_level(logging.WARNING):
        assert np.array_equal(device_times_on_host(t_host, t_device), t_host)
    assert reason in caplog.text


def test_a_link_delayed_throughout_is_not_mapped(caplog: pytest.LogCaptureFixture) -> None:
    """One fast sample among ones 0.2 s late: the map would put the run 0.2 s early."""
    t = np.arange(500) / RATE_HZ
    t_host = t + 0.2
    t_host[0] = t[0] + 0.001
    with caplog.at_level(logging.WARNING):
        assert np.array_equal(device_times_on_host(t_host, t), t_host)
    assert "later than the fastest" in caplog.text

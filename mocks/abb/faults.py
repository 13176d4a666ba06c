"""Fault switches of the mock IRC5; tests flip them while the mock runs."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class Faults:
    """What the mock does wrong on purpose. All off by default."""

    egm_loss: float = 0.0  # probability that an EgmRobot datagram is dropped
    egm_jitter_s: float = 0.0  # extra uniform random delay 0..jitter on each datagram
    egm_latency_s: float = 0.0  # fixed extra delay on each datagram
    egm_silent: bool = False  # the robot stops sending feedback (link lost)
    ignore_sensor: bool = False  # sensor datagrams never reach the controller (-> CommTimeout)
    http_503: bool = False  # every RWS request answers 503 Service Unavailable

"""Mock ABB IRC5 controller (RWS 1.0 + EGM) with an IRB-120 kinematic model."""

from mocks.abb.controller import MockIrc5
from mocks.abb.faults import Faults
from mocks.abb.kinematics import ServoProfile

__all__ = ["Faults", "MockIrc5", "ServoProfile"]

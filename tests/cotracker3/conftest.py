"""Shared fixtures for the CoTracker3 tests: the reference parity data in ../shared."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tracking.cotracker3.offline import CoTracker3Offline
from tracking.cotracker3.online import CoTracker3Online

from .parity import FIXTURES


def _require(name: str) -> Path:
    path = FIXTURES / name
    if not path.is_file():
        pytest.skip(f"CoTracker3 parity fixtures not available ({path} missing)")
    return path


def load_state(name: str) -> dict[str, torch.Tensor]:
    """A fixture state_dict cast to float32 (the stored fp16 values are exact in fp32)."""
    state = torch.load(_require(name), map_location="cpu", weights_only=True)
    return {k: v.float() for k, v in state.items()}


@pytest.fixture(scope="session", autouse=True)
def _threads() -> None:
    torch.set_num_threads(2)  # the fixtures were recorded with 2 threads


@pytest.fixture(scope="session")
def online_state() -> dict[str, torch.Tensor]:
    return load_state("online_state_fp16.pt")


@pytest.fixture(scope="session")
def offline_state() -> dict[str, torch.Tensor]:
    return load_state("offline_state_fp16.pt")


@pytest.fixture(scope="session")
def online_model(online_state: dict[str, torch.Tensor]) -> CoTracker3Online:
    model = CoTracker3Online().eval()
    model.load_state_dict(online_state, strict=True)
    return model


@pytest.fixture(scope="session")
def offline_model(offline_state: dict[str, torch.Tensor]) -> CoTracker3Offline:
    model = CoTracker3Offline().eval()
    model.load_state_dict(offline_state, strict=True)
    return model


def _case(name: str) -> dict[str, np.ndarray]:
    with np.load(_require(name)) as data:
        return dict(data)


@pytest.fixture(scope="session")
def online_case() -> dict[str, np.ndarray]:
    return _case("online_case.npz")


@pytest.fixture(scope="session")
def offline_case() -> dict[str, np.ndarray]:
    return _case("offline_case.npz")


@pytest.fixture(scope="session")
def predictor_case() -> dict[str, np.ndarray]:
    return _case("predictor_case.npz")

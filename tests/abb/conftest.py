"""Fixtures: a running mock IRC5 on loopback and a free UDP port for the EGM client."""

from __future__ import annotations

import socket
from collections.abc import Iterator

import pytest

from mocks.abb import MockIrc5


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nothing is bound to right now."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.fixture
def free_port():
    """A factory for free loopback ports."""
    return free_udp_port


@pytest.fixture
def egm_port() -> int:
    return free_udp_port()


@pytest.fixture
def ctl(egm_port: int) -> Iterator[MockIrc5]:
    with MockIrc5(egm_remote=("127.0.0.1", egm_port)) as mock:
        yield mock

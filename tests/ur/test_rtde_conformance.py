"""ur_rtde's own receive and control interfaces against the mock UR controller (one per module)."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from mocks.ur import MockURController

pytestmark = pytest.mark.network

HOST = "127.0.0.2"
RATE_HZ = 125.0


@pytest.fixture(scope="module")
def mock() -> Iterator[MockURController]:
    with MockURController(HOST) as m:
        yield m


@pytest.fixture(scope="module")
def rtde(mock: MockURController) -> Iterator[tuple[object, object]]:
    import rtde_control
    import rtde_receive

    rcv = rtde_receive.RTDEReceiveInterface(HOST, RATE_HZ)
    ctl = rtde_control.RTDEControlInterface(HOST, RATE_HZ)
    yield rcv, ctl
    ctl.stopScript()
    ctl.disconnect()
    rcv.disconnect()


def _mock_pose(mock: MockURController) -> np.ndarray:
    return np.asarray(mock.state()["pose"], dtype=float)


def test_receive_reports_pose_and_an_advancing_timestamp(rtde, mock) -> None:
    rcv, _ = rtde
    t0, wall0 = rcv.getTimestamp(), time.monotonic()
    time.sleep(0.4)
    t1, wall1 = rcv.getTimestamp(), time.monotonic()
    assert t1 - t0 == pytest.approx(wall1 - wall0, abs=0.05)
    assert np.allclose(rcv.getActualTCPPose(), _mock_pose(mock), atol=1e-6)
    assert rcv.isConnected()
    assert rcv.getRuntimeState() == 2  # the control script is playing
    assert not rcv.isProtectiveStopped()


def test_movel_blocks_until_the_target_is_reached(rtde, mock) -> None:
    rcv, ctl = rtde
    start = np.asarray(rcv.getActualTCPPose())
    target = start.copy()
    target[:3] += [0.02, -0.01, 0.005]
    t = time.monotonic()
    assert ctl.moveL(list(target), 0.1, 1.0)
    elapsed = time.monotonic() - t
    # 22.9 mm at 100 mm/s with 0.1 s ramps: about 0.33 s
    assert 0.25 < elapsed < 1.5
    assert np.allclose(_mock_pose(mock)[:3], target[:3], atol=1e-6)
    time.sleep(0.05)
    assert np.allclose(rcv.getActualTCPPose()[:3], target[:3], atol=1e-6)


def test_servol_stream_moves_the_arm_along_the_targets(rtde, mock) -> None:
    rcv, ctl = rtde
    start = np.asarray(rcv.getActualTCPPose())
    dt = 1.0 / RATE_HZ
    ys = []
    for k in range(1, 126):  # 1 s at 20 mm/s along y
        t_cycle = ctl.initPeriod()
        target = start.copy()
        target[1] += 0.02 * k * dt
        assert ctl.servoL(list(target), 0.5, 0.5, dt, 0.05, 600)
        ctl.waitPeriod(t_cycle)
        ys.append(rcv.getActualTCPPose()[1] - start[1])
    assert ctl.servoStop(2.0)
    moved = _mock_pose(mock)[1] - start[1]
    assert moved == pytest.approx(0.02, abs=1e-3)
    assert np.all(np.diff(ys) >= -1e-9)  # monotone, no overshoot back
    assert mock.state()["mode"] == "idle"


def test_stopl_halts_an_asynchronous_movel(rtde, mock) -> None:
    rcv, ctl = rtde
    start = np.asarray(rcv.getActualTCPPose())
    target = start.copy()
    target[0] -= 0.05
    assert ctl.moveL(list(target), 0.05, 0.5, True)
    time.sleep(0.3)
    assert mock.state()["mode"] == "linear"
    ctl.stopL(1.0)
    state = mock.state()
    assert state["mode"] == "idle" and state["speed_m_s"] == 0.0
    travelled = start[0] - state["pose"][0]
    assert 0.005 < travelled < 0.03  # stopped well short of the 50 mm target


def test_a_second_control_client_finds_the_registers_in_use(rtde) -> None:
    import rtde_control

    with pytest.raises(RuntimeError, match="in use"):
        rtde_control.RTDEControlInterface(HOST, RATE_HZ)

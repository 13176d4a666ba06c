"""The EGM client's receive: the newest datagram by sequence number, stale and late counts."""

from __future__ import annotations

import socket
from collections.abc import Iterator

import pytest

from drivers.abb import egm_schema as pb
from drivers.abb.egm import EgmClient

pytestmark = pytest.mark.network


@pytest.fixture
def link(egm_port: int) -> Iterator[tuple[EgmClient, socket.socket]]:
    client = EgmClient(egm_port, "127.0.0.1")
    robot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    robot.connect(("127.0.0.1", egm_port))
    yield client, robot
    robot.close()
    client.close()


def _send(robot: socket.socket, *seqs: int) -> None:
    for seq in seqs:
        m = pb.EgmRobot()
        m.header.seqno, m.header.tm, m.header.mtype = seq, 4 * seq, pb.MSGTYPE_DATA
        m.motorState.state = pb.MOTORS_ON
        robot.send(m.SerializeToString())


def test_the_newest_by_sequence_number_wins_and_a_reordered_one_is_late(link) -> None:
    client, robot = link
    _send(robot, 1)
    assert client.receive(1.0).seq == 1
    _send(robot, 4, 2, 3)  # read together: 4 is the newest, 2 and 3 are stale
    assert client.receive(1.0).seq == 4
    assert (client.stale, client.late) == (2, 0)
    _send(robot, 3, 5)  # 3 comes again after 4 went back: late, never returned
    assert client.receive(1.0).seq == 5
    _send(robot, 5)  # only an old one: nothing new within the timeout
    assert client.receive(0.05) is None
    assert (client.stale, client.late) == (2, 2)


def test_a_new_session_may_count_from_anew(link) -> None:
    client, robot = link
    _send(robot, 500)
    assert client.receive(1.0).seq == 500
    client.flush()
    _send(robot, 1)
    assert client.receive(1.0).seq == 1

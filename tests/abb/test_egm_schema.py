"""The private-pool EGM schema: wire-compatible with abb-robot-client and coexisting with it."""

from __future__ import annotations

from abb_robot_client._egm_protobuf import egm_pb2
from google.protobuf import descriptor_pool

from drivers.abb import egm_schema as pb


def test_not_registered_in_the_default_pool():
    default = descriptor_pool.Default()
    assert default.FindMessageTypeByName("abb.egm.EgmRobot").file.name != "stereotap/egm.proto"
    assert pb.EgmRobot.DESCRIPTOR.file.pool is not default


def test_robot_message_round_trips_to_the_reference_schema():
    m = pb.EgmRobot()
    m.header.seqno, m.header.tm, m.header.mtype = 7, 1234, pb.MSGTYPE_DATA
    m.feedBack.joints.joints.extend([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    m.feedBack.cartesian.pos.x, m.feedBack.cartesian.pos.y, m.feedBack.cartesian.pos.z = 1, 2, 3
    o = m.feedBack.cartesian.orient
    o.u0, o.u1, o.u2, o.u3 = 0, 0, 1, 0
    m.motorState.state = pb.MOTORS_ON
    m.mciState.state = pb.MCI_RUNNING
    m.torqueRef.joints.append(0.5)  # RW7 field: ignored by the RW6 schema, no error
    ref = egm_pb2.EgmRobot()
    ref.ParseFromString(m.SerializeToString())
    assert ref.header.seqno == 7 and ref.header.mtype == egm_pb2.EgmHeader.MSGTYPE_DATA
    assert list(ref.feedBack.joints.joints) == [1, 2, 3, 4, 5, 6]
    assert ref.motorState.state == egm_pb2.EgmMotorState.MOTORS_ON
    assert ref.feedBack.cartesian.orient.u2 == 1


def test_sensor_message_from_the_reference_client_parses():
    s = egm_pb2.EgmSensor()
    s.header.seqno, s.header.mtype = 3, egm_pb2.EgmHeader.MSGTYPE_CORRECTION
    s.planned.joints.joints.extend([10.0] * 6)
    s.speedRef.joints.joints.extend([1.0] * 6)
    m = pb.EgmSensor()
    m.ParseFromString(s.SerializeToString())
    assert m.header.seqno == 3 and list(m.planned.joints.joints) == [10.0] * 6
    assert list(m.speedRef.joints.joints) == [1.0] * 6

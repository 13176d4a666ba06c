"""abb-robot-client, unmodified, against the mock IRC5 (its own test scenarios, URL changed)."""

from __future__ import annotations

import contextlib
import queue
import time

import numpy as np
import pytest
from abb_robot_client import rws as abb_rws
from abb_robot_client.egm import EGM

from mocks.abb.controller import wait_until

pytestmark = pytest.mark.network


@pytest.fixture
def client(ctl):
    c = abb_rws.RWS(ctl.rws_url)
    yield c
    c.close()


def test_controller_state_and_logout(ctl, client):
    assert client.get_controller_state() == "motoron"
    assert client.get_operation_mode() == "AUTO"
    assert client.get_execution_state().ctrlexecstate == "stopped"
    assert ctl.rws_sessions == 1
    client.close()
    assert ctl.rws_sessions == 0


def test_wrong_password_is_refused(ctl):
    c = abb_rws.RWS(ctl.rws_url, "Default User", "wrong")
    with pytest.raises(abb_rws.ABBException):
        c.get_controller_state()
    assert ctl.rws_sessions == 0


def test_execution_start_stop_and_tasks(ctl, client):
    tasks = client.get_tasks()
    assert tasks["T_ROB1"].motiontask and tasks["T_ROB1"].active
    client.resetpp()
    client.start(cycle="forever")
    assert client.get_execution_state().ctrlexecstate == "running"
    assert ctl.program.running
    client.stop()
    assert client.get_execution_state().ctrlexecstate == "stopped"
    assert not ctl.program.running


def test_motors_off_refuses_start(ctl, client):
    client.set_controller_state("motoroff")
    assert client.get_controller_state() == "motoroff"
    with pytest.raises(abb_rws.ABBException):
        client.start()


def test_signals_digital_analog_and_other_unit(client):
    client.set_digital_io("stop_egm", 1)
    assert client.get_digital_io("stop_egm") == 1
    client.set_digital_io("stop_egm", 0)
    assert client.get_digital_io("stop_egm") == 0
    client.set_analog_io("mode", 3.25)
    assert client.get_analog_io("mode") == pytest.approx(3.25)
    client.set_digital_io("DO1", True, "DeviceNet", "d651")
    assert client.get_digital_io("DO1", "DeviceNet", "d651") == 1
    client.set_analog_io("AO1", -1.5, "DeviceNet", "d651")
    assert client.get_analog_io("AO1", "DeviceNet", "d651") == pytest.approx(-1.5)


def test_rapid_variables_task_and_module_qualified(client):
    client.set_rapid_variable("st_egm_conv_mm", "0.25")
    assert client.get_rapid_variable("st_egm_conv_mm") == "0.25"
    assert client.get_rapid_variable_num("st_egm_conv_mm", "T_ROB1/StereotapLab") == 0.25
    client.set_rapid_variable_num("st_egm_rate_ms", 8, "T_ROB1/StereotapLab")
    assert client.get_rapid_variable_num("st_egm_rate_ms") == 8
    jt = client.get_rapid_variable_jointtarget("st_jtarget")
    assert np.rad2deg(jt.robax)[1] == pytest.approx(30.0)
    names = {s["name"] for s in client.get_rapid_variables()}
    assert {"st_cmd", "st_ack", "st_target"} <= names
    with pytest.raises(abb_rws.ABBException):
        client.get_rapid_variable("no_such_var")


def test_robtarget_jointtarget_agree_with_kinematics(ctl, client):
    rt = client.get_robtarget()
    jt = client.get_jointtarget()
    np.testing.assert_allclose(rt.trans, [400.0, 0.0, 300.0], atol=0.01)
    np.testing.assert_allclose(np.abs(rt.rot), [0, 0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(np.deg2rad(jt.robax), ctl.motion.joints_rad, atol=1e-6)


def test_movel_through_rapid_variables(ctl, client):
    client.start(cycle="forever")
    client.set_rapid_variable(
        "st_target", "[[430,-20,320],[0,0,1,0],[0,0,0,0],[9E9,9E9,9E9,9E9,9E9,9E9]]"
    )
    client.set_rapid_variable("st_speed", "[200,500,5000,1000]")
    client.set_rapid_variable("st_cmd", "1")
    assert wait_until(lambda: client.get_rapid_variable("st_ack") == "1", 5.0)
    np.testing.assert_allclose(client.get_robtarget().trans, [430, -20, 320], atol=0.01)


def test_event_log_and_speedratio(client):
    client.start()
    entries = client.read_event_log()
    assert entries[0].code == 10052 and entries[0].seqnum > entries[-1].seqnum
    client.set_speedratio(50)
    assert client.get_speedratio() == 50


def test_subscription_delivers_signal_variable_and_execution_events(ctl, client):
    events: queue.Queue = queue.Queue()
    R, P, T = (
        abb_rws.SubscriptionResourceRequest,
        abb_rws.SubscriptionResourcePriority,
        abb_rws.SubscriptionResourceType,
    )
    sub = client.subscribe(
        [
            R(T.Signal, P.High, "stop_egm"),
            R(T.PersVar, P.High, "st_ack"),
            R(T.ExecutionState, P.Medium),
        ],
        events.put,
    )
    try:
        time.sleep(0.3)  # let the WebSocket connect
        client.set_digital_io("stop_egm", 1)
        client.set_rapid_variable("st_ack", "7")
        client.start()
        got = []
        end = time.monotonic() + 5
        while time.monotonic() < end and len(got) < 3:
            with contextlib.suppress(queue.Empty):
                got.append(events.get(timeout=0.2))
        kinds = {type(e).__name__: e for e in got}
        assert kinds["Signal"].name == "stop_egm" and kinds["Signal"].lvalue == "1"
        # the client puts the first path segment (task) in `name` and the last in `task`
        assert "st_ack" in tuple(kinds["VariableValue"]) and kinds["VariableValue"].value == "7"
        assert kinds["RAPIDExecutionState"].ctrlexecstate == "running"
    finally:
        sub.close()


def _run_egm(ctl, client, port, cmd, send, until_s=3.0):
    egm = EGM(port=port)
    try:
        client.start()
        client.set_rapid_variable("st_cmd", str(cmd))
        ok, state = egm.receive_from_robot(2.0)
        assert ok and state.motors_on and state.rapid_running
        end = time.monotonic() + until_s
        while time.monotonic() < end:
            ok, state = egm.receive_from_robot(0.1)
            if ok:
                send(egm)
        client.set_digital_io("stop_egm", 1)
        assert wait_until(lambda: client.get_rapid_variable("st_ack") == "1", 2.0)
        assert client.get_rapid_variable("st_error") == '""'
        return state
    finally:
        egm.close()


def test_egm_joint_command_converges(ctl, client, egm_port):
    target_deg = np.array([5.0, 35.0, 10.0, -5.0, 40.0, 10.0])
    _run_egm(ctl, client, egm_port, 4, lambda egm: egm.send_to_robot(target_deg))
    np.testing.assert_allclose(client.get_jointtarget().robax, target_deg, atol=0.1)


def test_egm_pose_command_converges(ctl, client, egm_port):
    pos, quat = np.array([415.0, -12.0, 285.0]), np.array([0.0, 0.0, 1.0, 0.0])
    state = _run_egm(ctl, client, egm_port, 3, lambda egm: egm.send_to_robot_cart(pos, quat))
    np.testing.assert_allclose(state.cartesian[0], pos, atol=0.1)
    rt = client.get_robtarget()
    np.testing.assert_allclose(rt.trans, pos, atol=0.1)
    np.testing.assert_allclose(np.abs(rt.rot), quat, atol=1e-3)

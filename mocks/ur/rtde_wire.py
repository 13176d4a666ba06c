"""RTDE protocol v2 framing and the variable type table, as the mock controller serves them.

Every packet is `uint16 size (incl. header) | uint8 type | payload`, big-endian throughout.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Mapping, Sequence

REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
CONTROL_PACKAGE_START = ord("S")
CONTROL_PACKAGE_PAUSE = ord("P")

HEADER = struct.Struct(">HB")

# struct format per RTDE type name
TYPE_FORMATS: dict[str, str] = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}

_OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE",
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32",
    "safety_status": "INT32",
    "runtime_state": "UINT32",
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "actual_digital_input_bits": "UINT64",
    "actual_digital_output_bits": "UINT64",
    "actual_tool_accelerometer": "VECTOR3D",
    "payload_cog": "VECTOR3D",
    "elbow_position": "VECTOR3D",
    "elbow_velocity": "VECTOR3D",
    "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE",
    "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE",
    "payload": "DOUBLE",
    "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32",
}
_VECTOR6D_OUTPUTS = {
    "target_q",
    "target_qd",
    "target_qdd",
    "target_current",
    "target_moment",
    "actual_q",
    "actual_qd",
    "actual_qdd",
    "actual_current",
    "actual_current_as_torque",
    "actual_moment",
    "joint_control_output",
    "actual_TCP_pose",
    "actual_TCP_speed",
    "actual_TCP_force",
    "target_TCP_pose",
    "target_TCP_speed",
    "joint_temperatures",
    "actual_joint_voltage",
    "ft_raw_wrench",
    "payload_inertia",
}
_INPUT_TYPES: dict[str, str] = {
    "external_force_torque": "VECTOR6D",
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8",
    "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8",
    "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8",
    "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
}
_REGISTER = re.compile(r"^(input|output)_(int|double|bit)_register_(\d+)$")
_REGISTER_TYPES = {"int": "INT32", "double": "DOUBLE", "bit": "BOOL"}


def _register_type(name: str, direction: str) -> str | None:
    m = _REGISTER.match(name)
    if m is None or m.group(1) != direction or int(m.group(3)) > 127:
        return None
    return _REGISTER_TYPES[m.group(2)]


def output_type(name: str) -> str | None:
    """RTDE type of an output variable, or None when the controller does not know it."""
    if name in _VECTOR6D_OUTPUTS:
        return "VECTOR6D"
    return _OUTPUT_TYPES.get(name) or _register_type(name, "output")


def input_type(name: str) -> str | None:
    """RTDE type of an input variable, or None when the controller does not know it."""
    return _INPUT_TYPES.get(name) or _register_type(name, "input")


def packet(kind: int, payload: bytes = b"") -> bytes:
    """One framed packet."""
    return HEADER.pack(HEADER.size + len(payload), kind) + payload


def recipe_struct(types: Sequence[str]) -> struct.Struct:
    """The packed layout of a recipe's values."""
    return struct.Struct(">" + "".join(TYPE_FORMATS[t] for t in types))


def _zero(t: str) -> object:
    fmt = TYPE_FORMATS[t]
    n = int(fmt[:-1]) if len(fmt) > 1 else 1
    v: object = False if fmt == "?" else (0.0 if fmt[-1] == "d" else 0)
    return [v] * n if n > 1 else v


def pack_values(
    layout: struct.Struct, names: Sequence[str], types: Sequence[str], values: Mapping[str, object]
) -> bytes:
    """Pack `values[name]` for each recipe variable (zeros for what the state does not hold)."""
    flat: list[object] = []
    for name, t in zip(names, types, strict=True):
        v = values.get(name, None)
        if v is None:
            v = _zero(t)
        if isinstance(v, list | tuple):
            flat.extend(v)
        else:
            flat.append(v)
    return layout.pack(*flat)


def unpack_values(
    layout: struct.Struct, names: Sequence[str], types: Sequence[str], data: bytes
) -> dict[str, object]:
    """Decode a recipe's packed values into name -> value (vectors as lists)."""
    flat = list(layout.unpack(data[: layout.size]))
    out: dict[str, object] = {}
    k = 0
    for name, t in zip(names, types, strict=True):
        fmt = TYPE_FORMATS[t]
        n = int(fmt[:-1]) if len(fmt) > 1 else 1
        out[name] = flat[k : k + n] if n > 1 else flat[k]
        k += n
    return out

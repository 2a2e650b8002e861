"""The RTDE wire format (package types, variable types, encode/decode) and socket helpers."""

from __future__ import annotations

import socket
import struct
from collections.abc import Sequence
from typing import Any

# RTDE package types (RTDE guide, "Protocol").
RTDE_REQUEST_PROTOCOL_VERSION = ord("V")
RTDE_GET_URCONTROL_VERSION = ord("v")
RTDE_TEXT_MESSAGE = ord("M")
RTDE_DATA_PACKAGE = ord("U")
RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
RTDE_CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
RTDE_CONTROL_PACKAGE_START = ord("S")
RTDE_CONTROL_PACKAGE_PAUSE = ord("P")

# struct formats of the RTDE data types (all big-endian on the wire).
_TYPE_FORMATS: dict[str, str] = {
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

_V6D = (
    "target_q target_qd target_qdd target_current target_moment actual_q actual_qd "
    "actual_current joint_control_output actual_TCP_pose actual_TCP_speed actual_TCP_force "
    "target_TCP_pose target_TCP_speed joint_temperatures actual_joint_voltage "
    "actual_current_window actual_current_as_torque ft_raw_wrench payload_inertia "
    "external_force_torque"
).split()
_DOUBLE = (
    "timestamp actual_execution_time speed_scaling target_speed_fraction actual_momentum "
    "actual_main_voltage actual_robot_voltage actual_robot_current standard_analog_input0 "
    "standard_analog_input1 standard_analog_output0 standard_analog_output1 io_current "
    "euromap67_24V_voltage euromap67_24V_current tool_analog_input0 tool_analog_input1 "
    "tool_output_current tool_temperature tcp_force_scalar payload "
    "joint_position_deviation_ratio collision_detection_ratio speed_slider_fraction "
    "standard_analog_output_0 standard_analog_output_1"
).split()
_UINT32 = (
    "runtime_state robot_status_bits safety_status_bits analog_io_types euromap67_input_bits "
    "euromap67_output_bits tool_mode tool_analog_input_types output_bit_registers0_to_31 "
    "output_bit_registers32_to_63 input_bit_registers0_to_31 input_bit_registers32_to_63 "
    "script_control_line speed_slider_mask"
).split()
_INT32 = "robot_mode safety_mode safety_status tool_output_voltage time_scale_source".split()
_UINT64 = "actual_digital_input_bits actual_digital_output_bits".split()
_UINT8 = (
    "tool_output_mode tool_digital_output0_mode tool_digital_output1_mode "
    "standard_digital_output_mask standard_configurable_digital_output_mask "
    "standard_digital_output standard_configurable_digital_output "
    "configurable_digital_output_mask configurable_digital_output "
    "standard_analog_output_mask standard_analog_output_type tool_digital_output_mask "
    "tool_digital_output"
).split()
_VECTOR3D = "actual_tool_accelerometer elbow_position elbow_velocity payload_cog".split()

VARIABLE_TYPES: dict[str, str] = {
    **dict.fromkeys(_V6D, "VECTOR6D"),
    **dict.fromkeys(_DOUBLE, "DOUBLE"),
    **dict.fromkeys(_UINT32, "UINT32"),
    **dict.fromkeys(_INT32, "INT32"),
    **dict.fromkeys(_UINT64, "UINT64"),
    **dict.fromkeys(_UINT8, "UINT8"),
    **dict.fromkeys(_VECTOR3D, "VECTOR3D"),
    "joint_mode": "VECTOR6INT32",
}


def variable_type(name: str) -> str:
    """The RTDE type of a variable name, or "NOT_FOUND" like the real controller answers."""
    if name in VARIABLE_TYPES:
        return VARIABLE_TYPES[name]
    for prefix, kind in (
        ("output_int_register_", "INT32"),
        ("input_int_register_", "INT32"),
        ("output_double_register_", "DOUBLE"),
        ("input_double_register_", "DOUBLE"),
        ("output_bit_register_", "BOOL"),
        ("input_bit_register_", "BOOL"),
    ):
        if name.startswith(prefix) and name[len(prefix) :].isdigit():
            return kind
    return "NOT_FOUND"


def recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("peer closed")
        buf.extend(chunk)
    return bytes(buf)


def rtde_frame(kind: int, payload: bytes = b"") -> bytes:
    return struct.pack(">HB", 3 + len(payload), kind) + payload


def pack_values(types: Sequence[str], values: Sequence[Any]) -> bytes:
    fmt = ">" + "".join(_TYPE_FORMATS.get(t, "d") for t in types)
    flat: list[Any] = []
    for t, v in zip(types, values, strict=True):
        if t.startswith("VECTOR"):
            flat.extend(v)
        else:
            flat.append(v)
    return struct.pack(fmt, *flat)


def unpack_values(types: Sequence[str], payload: bytes) -> list[Any]:
    out: list[Any] = []
    offset = 0
    for t in types:
        fmt = ">" + _TYPE_FORMATS[t]
        size = struct.calcsize(fmt)
        vals = struct.unpack_from(fmt, payload, offset)
        offset += size
        out.append(list(vals) if t.startswith("VECTOR") else vals[0])
    return out


def parse_names(payload: bytes) -> list[str]:
    # ur_rtde ends its variable lists with a comma.
    return [n for n in payload.decode("ascii").split(",") if n]


def listen(host: str, port: int) -> socket.socket:
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind((host, port))
    srv.listen(8)
    return srv


def close_listener(srv: socket.socket) -> None:
    # close() alone leaves a socket that another thread blocks in accept() on still
    # listening (Linux); shutdown() wakes that accept and frees the port.
    try:
        srv.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    close_socket(srv)


def close_socket(sock: socket.socket) -> None:
    try:
        sock.close()
    except OSError:
        pass

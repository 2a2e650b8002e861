"""Emulator of a Universal Robots e-Series controller, good enough for the real ur_rtde library.

Run it as its own process (`rebar-cell sim ursim` or `python -m drivers.sim.ursim`): ur_rtde
holds the GIL while its constructors connect, so an emulator thread in the same interpreter
as the client deadlocks.

It serves, on one host address:

- RTDE (default 30004): protocol v2 negotiation ('V'), controller version ('v'), output and
  input recipe setup ('O', 'I') with the real controller's variable types, start/pause
  ('S', 'P'), text messages ('M') and data packages ('U') at the recipe frequency (500 Hz max).
- the dashboard server (29999): the line protocol for the commands ur_rtde and `URArm` send.
- the script port (30003, plus any `extra_script_ports`): accepts the uploaded URScript; a
  program whose text defines `rtde_control` starts the register interpreter below.
- a control port (JSON lines, for tests): fault injection and state queries.

The register interpreter stands in for ur_rtde's `rtde_control` URScript: commands arrive in
`input_int_register_0` with arguments in `input_double_register_*`, and the script answers
on `output_int_register_0` (1 ready, 0 executing, 2 done; the client clears with command 0).
The joints follow the commands with simple kinematic models (see `JointSim`).

Everything runs in threads of this process: one acceptor per port, one reader per client and
one 500 Hz tick that steps the joints and writes the data packages.
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import math
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

log = logging.getLogger("rebar.ursim")

FloatArray = npt.NDArray[np.float64]

# --------------------------------------------------------------------------------------------
# Constants of the controller's interfaces
# --------------------------------------------------------------------------------------------

# RTDE package types (RTDE guide, "Protocol").
RTDE_REQUEST_PROTOCOL_VERSION = ord("V")
RTDE_GET_URCONTROL_VERSION = ord("v")
RTDE_TEXT_MESSAGE = ord("M")
RTDE_DATA_PACKAGE = ord("U")
RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
RTDE_CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
RTDE_CONTROL_PACKAGE_START = ord("S")
RTDE_CONTROL_PACKAGE_PAUSE = ord("P")

# Robot, safety and runtime states as the controller reports them over RTDE.
ROBOT_MODE_RUNNING = 7
SAFETY_MODE_NORMAL = 1
SAFETY_MODE_PROTECTIVE_STOP = 3
RUNTIME_STOPPED = 1
RUNTIME_PLAYING = 2
ROBOT_STATUS_POWER_ON = 1 << 0
ROBOT_STATUS_PROGRAM_RUNNING = 1 << 1
SAFETY_STATUS_NORMAL = 1 << 0
SAFETY_STATUS_PROTECTIVE_STOPPED = 1 << 2

# Script states on output_int_register_0 (ur_rtde's UR_CONTROLLER_* constants).
SCRIPT_EXECUTING = 0
SCRIPT_READY = 1
SCRIPT_DONE = 2

# Command ids of ur_rtde's control script that the interpreter implements.
CMD_NONE = 0
CMD_MOVEJ = 1
CMD_SPEEDJ = 9
CMD_SERVOJ = 11
CMD_SPEED_STOP = 15
CMD_SERVO_STOP = 16
CMD_SET_PAYLOAD = 17
CMD_GET_STEPTIME = 26
CMD_SET_TCP = 29
CMD_PROTECTIVE_STOP = 31
CMD_STOPL = 33
CMD_STOPJ = 34
CMD_SET_WATCHDOG = 35
CMD_IS_STEADY = 47
CMD_STOP_SCRIPT = 255
#: Commands the script handles without the done/clear handshake (ur_rtde streams them).
REALTIME_CMDS = frozenset({6, 9, 10, 11, 24, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})
#: Commands that are acknowledged as done without any effect on the joints.
NOOP_CMDS = frozenset({CMD_SET_PAYLOAD, CMD_SET_TCP, CMD_SET_WATCHDOG})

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


# --------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------

_UR10E_Q_MIN = (-2 * math.pi, -2 * math.pi, -math.pi, -2 * math.pi, -2 * math.pi, -2 * math.pi)
_UR10E_QD_MAX = (2 * math.pi / 3, 2 * math.pi / 3, math.pi, math.pi, math.pi, math.pi)


@dataclass(frozen=True)
class URSimConfig:
    host: str = "127.0.0.1"
    rtde_port: int = 30004
    dashboard_port: int = 29999
    script_port: int = 30003
    #: Further ports that accept scripts like `script_port` (30001/30002 on a real controller).
    extra_script_ports: tuple[int, ...] = ()
    #: JSON-lines control port for tests; 0 picks a free port (reported on the ready line).
    control_port: int = 0
    #: Controller cycle; RTDE data packages go out at most this often.
    tick_s: float = 0.002
    q0_rad: tuple[float, ...] = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)
    q_min_rad: tuple[float, ...] = _UR10E_Q_MIN
    q_max_rad: tuple[float, ...] = tuple(-v for v in _UR10E_Q_MIN)
    qd_max_rad_s: tuple[float, ...] = _UR10E_QD_MAX
    #: A real controller refuses to unlock a protective stop for 5 s after it happened.
    pstop_unlock_delay_s: float = 5.0
    controller_version: tuple[int, int, int, int] = (5, 11, 1, 108318)
    polyscope_version: str = "URSoftware 5.11.1.108318 (Mar 22 2021)"
    serial_number: str = "20205500001"
    robot_model: str = "UR10"


# --------------------------------------------------------------------------------------------
# Joint dynamics
# --------------------------------------------------------------------------------------------


class JointSim:
    """Joint positions that follow servoj/speedj/movej/stopj, inside the joint limits.

    Models, chosen to be exact and simple rather than faithful to UR's controller:
    servoj reaches each setpoint linearly in its `t` (as `SimArm`, which follows the
    streamed samples), speedj ramps each joint's speed with `a`, movej runs a trapezoidal
    speed profile along the straight line in joint space (leading axis at `v`, `a`, scaled
    by the speed fraction), stopj/servo stop ramp the speeds down with `a`. Every mode is
    capped at the joint speed limits; a joint reaching its position limit stops the arm
    and is reported as a protective stop by the controller.
    """

    def __init__(self, config: URSimConfig) -> None:
        self.q_min = np.asarray(config.q_min_rad, dtype=np.float64)
        self.q_max = np.asarray(config.q_max_rad, dtype=np.float64)
        self.qd_max = np.asarray(config.qd_max_rad_s, dtype=np.float64)
        self.q = np.asarray(config.q0_rad, dtype=np.float64).copy()
        self.qd = np.zeros_like(self.q)
        self.target_q = self.q.copy()
        self.mode = "idle"  # idle | servo | speed | movej | stop
        self._servo_target = self.q.copy()
        self._servo_left_s = 0.0
        self._speed_target = np.zeros_like(self.q)
        self._accel = 1.0
        self._speed_left_s = math.inf
        self._move_from = self.q.copy()
        self._move_to = self.q.copy()
        self._move_t_s = 0.0
        self._move_profile: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self.limit_hit = ""

    # -- commands --------------------------------------------------------------------------

    def servo(self, q_rad: FloatArray, t_s: float) -> None:
        self.mode = "servo"
        self._servo_target = q_rad.copy()
        self._servo_left_s = max(t_s, 1e-6)

    def speed(self, qd_rad_s: FloatArray, accel_rad_s2: float, t_s: float) -> None:
        self.mode = "speed"
        self._speed_target = np.clip(qd_rad_s, -self.qd_max, self.qd_max)
        self._accel = max(accel_rad_s2, 1e-6)
        self._speed_left_s = t_s if t_s > 0 else math.inf

    def movej(self, q_rad: FloatArray, v_rad_s: float, a_rad_s2: float) -> None:
        """Plan a trapezoid along the joint-space line; the leading axis runs at v and a."""
        self._move_from = self.q.copy()
        self._move_to = q_rad.copy()
        delta = self._move_to - self._move_from
        dist = float(np.max(np.abs(delta)))
        self.mode = "movej"
        self._move_t_s = 0.0
        if dist <= 0.0:
            self._move_profile = (0.0, 0.0, 0.0, 0.0)
            return
        # The joint whose limit binds first sets the line's speed cap.
        ratio = np.abs(delta) / dist
        with np.errstate(divide="ignore"):
            cap = float(np.min(np.where(ratio > 0, self.qd_max / ratio, np.inf)))
        v = max(min(v_rad_s, cap), 1e-6)
        a = max(a_rad_s2, 1e-6)
        t_acc = v / a
        if a * t_acc * t_acc > dist:  # triangular profile
            t_acc = math.sqrt(dist / a)
            v = a * t_acc
        t_flat = (dist - a * t_acc * t_acc) / v
        self._move_profile = (dist, v, a, t_acc + t_flat + t_acc)

    def stop(self, accel_rad_s2: float) -> None:
        self.mode = "stop"
        self._accel = max(accel_rad_s2, 1e-6)

    def halt(self) -> None:
        """Stop dead (protective stop, program stopped)."""
        self.mode = "idle"
        self.qd[:] = 0.0
        self.target_q = self.q.copy()

    @property
    def moving(self) -> bool:
        return self.mode != "idle" or bool(np.any(self.qd != 0.0))

    # -- time ------------------------------------------------------------------------------

    def step(self, dt_s: float) -> None:
        q_prev = self.q.copy()
        kind = self.mode
        if self.mode == "servo":
            if self._servo_left_s <= dt_s:
                q_new = self._servo_target.copy()
                self._servo_left_s = 0.0
            else:
                q_new = self.q + (self._servo_target - self.q) * (dt_s / self._servo_left_s)
                self._servo_left_s -= dt_s
            q_new = self._cap_speed(q_prev, q_new, dt_s)
            self.target_q = self._servo_target.copy()
        elif self.mode == "speed":
            dq = np.clip(self._speed_target - self.qd, -self._accel * dt_s, self._accel * dt_s)
            self.qd = self.qd + dq
            q_new = self.q + self.qd * dt_s
            self._speed_left_s -= dt_s
            if self._speed_left_s <= 0.0:
                self.mode = "stop"
            self.target_q = q_new.copy()
        elif self.mode == "movej":
            self._move_t_s += dt_s
            dist, v, a, total = self._move_profile
            if self._move_t_s >= total:
                q_new = self._move_to.copy()
                self.mode = "idle"
            else:
                s = _trapezoid_s(self._move_t_s, dist, v, a, total)
                q_new = self._move_from + (self._move_to - self._move_from) * (s / dist)
            self.target_q = q_new.copy()
        elif self.mode == "stop":
            speed = np.abs(self.qd)
            new_speed = np.maximum(speed - self._accel * dt_s, 0.0)
            self.qd = np.sign(self.qd) * new_speed
            q_new = self.q + self.qd * dt_s
            if not np.any(new_speed > 0.0):
                self.mode = "idle"
            self.target_q = q_new.copy()
        else:
            q_new = self.q
        if kind in ("servo", "movej"):
            self.qd = (q_new - q_prev) / dt_s
        elif kind == "idle":
            self.qd = np.zeros_like(self.q)
        clipped = np.clip(q_new, self.q_min, self.q_max)
        if np.any(clipped != q_new):
            j = int(np.argmax(np.abs(clipped - q_new)))
            self.limit_hit = f"joint {j} reached its position limit"
            self.q = clipped
            self.halt()
            return
        self.q = q_new

    def _cap_speed(self, q_prev: FloatArray, q_new: FloatArray, dt_s: float) -> FloatArray:
        step = q_new - q_prev
        limit = self.qd_max * dt_s
        return np.asarray(q_prev + np.clip(step, -limit, limit), dtype=np.float64)


def _trapezoid_s(t_s: float, dist: float, v: float, a: float, total: float) -> float:
    t_acc = v / a
    if t_s < t_acc:
        return 0.5 * a * t_s * t_s
    if t_s > total - t_acc:
        left = total - t_s
        return dist - 0.5 * a * left * left
    return 0.5 * a * t_acc * t_acc + v * (t_s - t_acc)


# --------------------------------------------------------------------------------------------
# Wire helpers
# --------------------------------------------------------------------------------------------


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("peer closed")
        buf.extend(chunk)
    return bytes(buf)


def rtde_frame(kind: int, payload: bytes = b"") -> bytes:
    return struct.pack(">HB", 3 + len(payload), kind) + payload


def _pack_values(types: Sequence[str], values: Sequence[Any]) -> bytes:
    fmt = ">" + "".join(_TYPE_FORMATS.get(t, "d") for t in types)
    flat: list[Any] = []
    for t, v in zip(types, values, strict=True):
        if t.startswith("VECTOR"):
            flat.extend(v)
        else:
            flat.append(v)
    return struct.pack(fmt, *flat)


def _unpack_values(types: Sequence[str], payload: bytes) -> list[Any]:
    out: list[Any] = []
    offset = 0
    for t in types:
        fmt = ">" + _TYPE_FORMATS[t]
        size = struct.calcsize(fmt)
        vals = struct.unpack_from(fmt, payload, offset)
        offset += size
        out.append(list(vals) if t.startswith("VECTOR") else vals[0])
    return out


def _names(payload: bytes) -> list[str]:
    # ur_rtde ends its variable lists with a comma.
    return [n for n in payload.decode("ascii").split(",") if n]


def _listen(host: str, port: int) -> socket.socket:
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind((host, port))
    srv.listen(8)
    return srv


# --------------------------------------------------------------------------------------------
# The emulator
# --------------------------------------------------------------------------------------------


@dataclass
class _RtdeClient:
    sock: socket.socket
    peer: str
    send_lock: threading.Lock = field(default_factory=threading.Lock)
    output_names: list[str] = field(default_factory=list)
    output_types: list[str] = field(default_factory=list)
    output_period_s: float = 0.002
    next_send_s: float = 0.0
    inputs: dict[int, tuple[list[str], list[str]]] = field(default_factory=dict)
    started: bool = False


@dataclass
class _Trigger:
    """A fault that fires at a wall time or after a number of servoj setpoints."""

    kind: str
    at_s: float | None = None
    after_setpoints: int | None = None


class URControllerEmulator:
    """The controller: servers, register interpreter, joint sim and fault injection."""

    def __init__(self, config: URSimConfig) -> None:
        self.config = config
        self.joints = JointSim(config)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._servers: list[socket.socket] = []
        self._endpoints: dict[
            socket.socket, tuple[int, Callable[[socket.socket, str], None], str]
        ] = {}
        self._rtde_clients: list[_RtdeClient] = []
        self._other_socks: list[socket.socket] = []
        self._inputs: dict[str, Any] = {"input_int_register_0": 0}
        self._outputs: dict[str, Any] = {}
        self._program_running = False
        self._script_state = SCRIPT_EXECUTING
        self._busy_cmd = CMD_NONE
        self._safety_mode = SAFETY_MODE_NORMAL
        self._pstop_since_s = 0.0
        self._speed_fraction = 1.0
        self._t0_s = time.monotonic()
        self._ticks = 0
        self._setpoints: list[list[float]] = []
        self._triggers: list[_Trigger] = []
        self._silent = False
        self._outage_s = 1.0
        self._reply_delay_s = 0.0
        self._data_period_s = 0.0
        self._scripts_received = 0
        self._commands_seen: dict[int, int] = {}
        self.control_port = 0

    # -- lifecycle -------------------------------------------------------------------------

    def start(self) -> URControllerEmulator:
        c = self.config
        self._serve(c.rtde_port, self._rtde_session, "rtde")
        self._serve(c.dashboard_port, self._dashboard_session, "dashboard")
        for port in (c.script_port, *c.extra_script_ports):
            self._serve(port, self._script_session, f"script:{port}")
        srv = self._serve(c.control_port, self._control_session, "control")
        self.control_port = int(srv.getsockname()[1])
        self._spawn(self._tick_loop, "tick")
        return self

    def _serve(
        self, port: int, handler: Callable[[socket.socket, str], None], name: str
    ) -> socket.socket:
        srv = _listen(self.config.host, port)
        self._servers.append(srv)
        self._endpoints[srv] = (port, handler, name)

        def accept_loop() -> None:
            while not self._stop.is_set():
                try:
                    conn, addr = srv.accept()
                except OSError:
                    return
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                peer = f"{addr[0]}:{addr[1]}"
                self._spawn(functools.partial(handler, conn, peer), f"{name}-client")

        self._spawn(accept_loop, f"{name}-accept")
        return srv

    def _spawn(self, fn: Callable[[], None], name: str) -> None:
        threading.Thread(target=fn, name=name, daemon=True).start()

    def stop(self) -> None:
        self._stop.set()
        for srv in self._servers:
            _close_listener(srv)
        self.drop_connections()

    def wait(self) -> None:
        while not self._stop.wait(0.2):
            pass

    def outage(self, refuse_s: float) -> None:
        """Drop every link and refuse connections for `refuse_s` (a controller reboot)."""
        with self._lock:
            servers = [s for s in self._servers if self._endpoints[s][2] != "control"]
            for srv in servers:
                self._servers.remove(srv)
        endpoints = [self._endpoints.pop(srv) for srv in servers]
        for srv in servers:
            _close_listener(srv)
        self.drop_connections()
        if self._stop.wait(refuse_s):
            return
        for port, handler, name in endpoints:
            self._serve(port, handler, name)
        log.warning("outage over: listening again")

    def drop_connections(self) -> None:
        """Close every client link (a pulled cable seen as a reset); keep listening."""
        with self._lock:
            socks = [c.sock for c in self._rtde_clients] + self._other_socks
            self._rtde_clients = []
            self._other_socks = []
        for s in socks:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            _close(s)

    # -- RTDE ------------------------------------------------------------------------------

    def _rtde_session(self, sock: socket.socket, peer: str) -> None:
        client = _RtdeClient(sock=sock, peer=peer)
        with self._lock:
            self._rtde_clients.append(client)
        try:
            while not self._stop.is_set():
                size, kind = struct.unpack(">HB", _recv_exact(sock, 3))
                payload = _recv_exact(sock, size - 3) if size > 3 else b""
                if self._silent:
                    continue  # a hung controller reads but never answers
                if kind != RTDE_DATA_PACKAGE and self._reply_delay_s > 0:
                    time.sleep(self._reply_delay_s)
                reply = self._rtde_handle(client, kind, payload)
                if reply is not None:
                    with client.send_lock:
                        sock.sendall(reply)
        except (OSError, ConnectionError, struct.error):
            pass
        finally:
            with self._lock:
                if client in self._rtde_clients:
                    self._rtde_clients.remove(client)
            _close(sock)

    def _rtde_handle(self, client: _RtdeClient, kind: int, payload: bytes) -> bytes | None:
        if kind == RTDE_REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", payload[:2])
            return rtde_frame(kind, struct.pack(">B", 1 if version in (1, 2) else 0))
        if kind == RTDE_GET_URCONTROL_VERSION:
            return rtde_frame(kind, struct.pack(">IIII", *self.config.controller_version))
        if kind == RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS:
            (frequency_hz,) = struct.unpack(">d", payload[:8])
            names = _names(payload[8:])
            types = [variable_type(n) for n in names]
            missing = [n for n, t in zip(names, types, strict=True) if t == "NOT_FOUND"]
            if missing:
                log.warning("rtde %s: unknown output variables %s", client.peer, missing)
                return rtde_frame(kind, struct.pack(">B", 0) + ",".join(types).encode())
            period = 1.0 / frequency_hz if frequency_hz > 0 else self.config.tick_s
            client.output_names = names
            client.output_types = types
            client.output_period_s = max(period, self.config.tick_s)
            return rtde_frame(kind, struct.pack(">B", 1) + ",".join(types).encode())
        if kind == RTDE_CONTROL_PACKAGE_SETUP_INPUTS:
            names = _names(payload)
            types = [variable_type(n) for n in names]
            if "NOT_FOUND" in types:
                log.warning("rtde %s: unknown input variables in %s", client.peer, names)
                return rtde_frame(kind, struct.pack(">B", 0) + ",".join(types).encode())
            recipe_id = len(client.inputs) + 1
            client.inputs[recipe_id] = (names, types)
            return rtde_frame(kind, struct.pack(">B", recipe_id) + ",".join(types).encode())
        if kind == RTDE_CONTROL_PACKAGE_START:
            client.started = True
            client.next_send_s = time.monotonic()
            return rtde_frame(kind, struct.pack(">B", 1))
        if kind == RTDE_CONTROL_PACKAGE_PAUSE:
            client.started = False
            return rtde_frame(kind, struct.pack(">B", 1))
        if kind == RTDE_TEXT_MESSAGE:
            return None
        if kind == RTDE_DATA_PACKAGE:
            recipe_id = payload[0]
            if recipe_id not in client.inputs:
                log.warning("rtde %s: data package for unknown recipe %d", client.peer, recipe_id)
                return None
            names, types = client.inputs[recipe_id]
            values = _unpack_values(types, payload[1:])
            self._on_inputs(dict(zip(names, values, strict=True)))
            return None
        log.warning("rtde %s: unknown package type %r", client.peer, chr(kind))
        return None

    def _on_inputs(self, values: dict[str, Any]) -> None:
        with self._lock:
            self._inputs.update(values)
            if values.get("speed_slider_mask", 0) & 1:
                self._speed_fraction = min(max(float(values["speed_slider_fraction"]), 0.0), 1.0)
            cmd = int(values.get("input_int_register_0", -1))
            if cmd in REALTIME_CMDS and self._program_running:
                self._realtime(cmd)

    def _reg(self, i: int) -> float:
        return float(self._inputs.get(f"input_double_register_{i}", 0.0))

    def _q_regs(self) -> FloatArray:
        return np.array([self._reg(i) for i in range(6)], dtype=np.float64)

    def _realtime(self, cmd: int) -> None:
        self._commands_seen[cmd] = self._commands_seen.get(cmd, 0) + 1
        if self._safety_mode != SAFETY_MODE_NORMAL:
            return
        if cmd == CMD_SERVOJ:
            q = self._q_regs()
            self._setpoints.append([float(v) for v in q])
            self.joints.servo(q, self._reg(8))
            self._check_triggers()
        elif cmd == CMD_SPEEDJ:
            self.joints.speed(self._q_regs(), self._reg(6), self._reg(7))
        elif cmd == CMD_GET_STEPTIME:
            self._outputs["output_double_register_0"] = self.config.tick_s

    # -- script interpreter ----------------------------------------------------------------

    def _interpret(self) -> None:
        """One controller cycle of ur_rtde's control script main loop."""
        if not self._program_running:
            return
        cmd = int(self._inputs.get("input_int_register_0", 0))
        if self._script_state == SCRIPT_READY:
            if cmd == CMD_NONE or cmd in REALTIME_CMDS:
                return
            self._commands_seen[cmd] = self._commands_seen.get(cmd, 0) + 1
            if cmd == CMD_STOP_SCRIPT:
                self._stop_program("stop script command")
                return
            self._script_state = SCRIPT_EXECUTING
            self._busy_cmd = cmd
            self._start_command(cmd)
        elif self._script_state == SCRIPT_EXECUTING:
            if not self._command_finished(self._busy_cmd):
                return
            self._busy_cmd = CMD_NONE
            self._script_state = SCRIPT_DONE
        elif self._script_state == SCRIPT_DONE and cmd == CMD_NONE:
            self._script_state = SCRIPT_READY

    def _start_command(self, cmd: int) -> None:
        if cmd == CMD_MOVEJ:
            frac = self._speed_fraction
            self.joints.movej(self._q_regs(), self._reg(6) * frac, self._reg(7) * frac * frac)
        elif cmd in (CMD_STOPJ, CMD_STOPL, CMD_SERVO_STOP, CMD_SPEED_STOP):
            accel = self._reg(0) if self._reg(0) > 0 else 10.0
            if self.joints.moving:
                self.joints.stop(accel)
        elif cmd == CMD_IS_STEADY:
            self._outputs["output_int_register_1"] = 0 if self.joints.moving else 1
        elif cmd == CMD_PROTECTIVE_STOP:
            self.protective_stop("triggerProtectiveStop")
        elif cmd in NOOP_CMDS:
            pass
        else:
            # The real script would run a function this emulator lacks; failing loudly (the
            # program stops, ur_rtde reports "control script is not running") beats acting
            # as if it had worked.
            log.error("control script command %d is not emulated: stopping the program", cmd)
            self._stop_program(f"command {cmd} not emulated")

    def _command_finished(self, cmd: int) -> bool:
        if cmd == CMD_MOVEJ and int(self._inputs.get("input_int_register_1", 0)) == 0:
            return self.joints.mode != "movej"
        if cmd in (CMD_STOPJ, CMD_STOPL, CMD_SERVO_STOP, CMD_SPEED_STOP):
            return self.joints.mode in ("idle",)
        return True

    def _stop_program(self, why: str) -> None:
        log.info("program stopped: %s", why)
        self._program_running = False
        self._script_state = SCRIPT_EXECUTING
        self._busy_cmd = CMD_NONE
        if self.joints.moving:
            self.joints.stop(10.0)

    def _start_program(self) -> None:
        with self._lock:
            if self._safety_mode != SAFETY_MODE_NORMAL:
                log.warning("script received during a protective stop: not started")
                return
            self._scripts_received += 1
            self._program_running = True
            self._script_state = SCRIPT_READY
            self._busy_cmd = CMD_NONE
            self._outputs = {}

    # -- faults ----------------------------------------------------------------------------

    def protective_stop(self, why: str) -> None:
        with self._lock:
            log.warning("protective stop: %s", why)
            self._safety_mode = SAFETY_MODE_PROTECTIVE_STOP
            self._pstop_since_s = time.monotonic()
            self.joints.halt()
            self._program_running = False
            self._script_state = SCRIPT_EXECUTING
            self._busy_cmd = CMD_NONE

    def unlock_protective_stop(self) -> str:
        with self._lock:
            if self._safety_mode != SAFETY_MODE_PROTECTIVE_STOP:
                return "Protective stop releasing"
            if time.monotonic() - self._pstop_since_s < self.config.pstop_unlock_delay_s:
                return (
                    "Cannot unlock protective stop until 5s after occurrence. Always inspect "
                    "cause of protective stop before unlocking"
                )
            self._safety_mode = SAFETY_MODE_NORMAL
            return "Protective stop releasing"

    def _check_triggers(self) -> None:
        now = time.monotonic()
        due: list[_Trigger] = []
        for trig in self._triggers:
            if trig.at_s is not None and now >= trig.at_s:
                due.append(trig)
            elif trig.after_setpoints is not None and len(self._setpoints) >= trig.after_setpoints:
                due.append(trig)
        for trig in due:
            self._triggers.remove(trig)
            self._fire(trig.kind)

    def _fire(self, kind: str) -> None:
        if kind == "pstop":
            self.protective_stop("injected")
        elif kind == "drop":
            log.warning("injected: dropping every connection")
            threading.Thread(target=self.drop_connections, daemon=True).start()
        elif kind == "outage":
            log.warning("injected: outage of %.3g s", self._outage_s)
            threading.Thread(target=self.outage, args=(self._outage_s,), daemon=True).start()
        elif kind == "silence":
            log.warning("injected: the controller stops answering")
            self._silent = True
        elif kind == "exit":
            log.warning("injected: the controller process exits")
            os._exit(3)

    # -- tick ------------------------------------------------------------------------------

    def _tick_loop(self) -> None:
        dt = self.config.tick_s
        next_s = time.monotonic()
        while not self._stop.is_set():
            next_s += dt
            delay = next_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.05:
                next_s = time.monotonic()  # fell far behind (loaded host): do not burst
            with self._lock:
                self._ticks += 1
                self.joints.step(dt)
                if self.joints.limit_hit:
                    reason = self.joints.limit_hit
                    self.joints.limit_hit = ""
                    self.protective_stop(reason)
                self._interpret()
                self._check_triggers()
                clients = list(self._rtde_clients) if not self._silent else []
                snapshot = self._state_values()
            now = time.monotonic()
            for client in clients:
                if not client.started or not client.output_names or now < client.next_send_s:
                    continue
                period = max(client.output_period_s, self._data_period_s)
                client.next_send_s = max(client.next_send_s + period, now - period)
                try:
                    values = [snapshot(n) for n in client.output_names]
                    frame = rtde_frame(
                        RTDE_DATA_PACKAGE,
                        struct.pack(">B", 1) + _pack_values(client.output_types, values),
                    )
                    with client.send_lock:
                        client.sock.sendall(frame)
                except (OSError, struct.error) as err:
                    log.info("rtde %s: send failed (%s): dropping the client", client.peer, err)
                    _close(client.sock)

    def _state_values(self) -> Callable[[str], Any]:
        j = self.joints
        safety_bits = (
            SAFETY_STATUS_PROTECTIVE_STOPPED
            if self._safety_mode == SAFETY_MODE_PROTECTIVE_STOP
            else SAFETY_STATUS_NORMAL
        )
        robot_bits = ROBOT_STATUS_POWER_ON | (
            ROBOT_STATUS_PROGRAM_RUNNING if self._program_running else 0
        )
        fixed: dict[str, Any] = {
            "timestamp": self._ticks * self.config.tick_s,
            "actual_q": [float(v) for v in j.q],
            "actual_qd": [float(v) for v in j.qd],
            "target_q": [float(v) for v in j.target_q],
            "target_qd": [float(v) for v in j.qd],
            "robot_mode": ROBOT_MODE_RUNNING,
            "safety_mode": self._safety_mode,
            "safety_status": self._safety_mode,
            "safety_status_bits": safety_bits,
            "robot_status_bits": robot_bits,
            "runtime_state": RUNTIME_PLAYING if self._program_running else RUNTIME_STOPPED,
            "speed_scaling": 1.0,
            "target_speed_fraction": self._speed_fraction,
            "output_int_register_0": self._script_state if self._program_running else 0,
            "joint_mode": [253] * 6,  # JOINT_RUNNING_MODE
        }
        outputs = dict(self._outputs)

        def value(name: str) -> Any:
            if name in fixed:
                return fixed[name]
            if name in outputs:
                return outputs[name]
            kind = variable_type(name)
            if kind == "VECTOR6D":
                return [0.0] * 6
            if kind == "VECTOR3D":
                return [0.0] * 3
            if kind in ("VECTOR6INT32", "VECTOR6UINT32"):
                return [0] * 6
            if kind == "DOUBLE":
                return 0.0
            if kind == "BOOL":
                return False
            return 0

        return value

    # -- dashboard -------------------------------------------------------------------------

    def _dashboard_session(self, sock: socket.socket, peer: str) -> None:
        with self._lock:
            self._other_socks.append(sock)
        try:
            if self._reply_delay_s > 0:
                time.sleep(self._reply_delay_s)
            if not self._silent:
                sock.sendall(b"Connected: Universal Robots Dashboard Server\n")
            buf = b""
            while not self._stop.is_set():
                chunk = sock.recv(4096)
                if not chunk:
                    return
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    cmd = line.decode("utf-8", "replace").strip()
                    if self._silent:
                        continue
                    if self._reply_delay_s > 0:
                        time.sleep(self._reply_delay_s)
                    reply, close = self._dashboard_reply(cmd)
                    sock.sendall(reply.encode() + b"\n")
                    if close:
                        return
        except OSError:
            pass
        finally:
            _close(sock)

    def _dashboard_reply(self, cmd: str) -> tuple[str, bool]:
        low = cmd.lower()
        c = self.config
        with self._lock:
            pstop = self._safety_mode == SAFETY_MODE_PROTECTIVE_STOP
            running = self._program_running
        safety = "PROTECTIVE_STOP" if pstop else "NORMAL"
        if low == "polyscopeversion":
            return c.polyscope_version, False
        if low == "get serial number":
            return c.serial_number, False
        if low == "get robot model":
            return c.robot_model, False
        if low == "is in remote control":
            return "true", False
        if low == "robotmode":
            return "Robotmode: RUNNING", False
        if low == "safetymode":
            return f"Safetymode: {safety}", False
        if low == "safetystatus":
            return f"Safetystatus: {safety}", False
        if low == "running":
            return f"Program running: {'true' if running else 'false'}", False
        if low == "programstate":
            return ("PLAYING rtde_control" if running else "STOPPED <unnamed>"), False
        if low == "close safety popup":
            return "closing safety popup", False
        if low == "close popup":
            return "closing popup", False
        if low.startswith("popup "):
            return "showing popup", False
        if low == "unlock protective stop":
            return self.unlock_protective_stop(), False
        if low == "stop":
            with self._lock:
                self._stop_program("dashboard stop")
            return "Stopped", False
        if low == "power on":
            return "Powering on", False
        if low == "brake release":
            return "Brake releasing", False
        if low.startswith("addtolog"):
            return "Added log message", False
        if low == "get loaded program":
            return "No program loaded", False
        if low == "quit":
            return "Disconnected", True
        return f"could not understand: '{cmd}'", False

    # -- script port -----------------------------------------------------------------------

    def _script_session(self, sock: socket.socket, peer: str) -> None:
        with self._lock:
            self._other_socks.append(sock)
        buf = bytearray()
        try:
            sock.settimeout(0.05)
            while not self._stop.is_set():
                try:
                    chunk = sock.recv(65536)
                except TimeoutError:
                    # A pause in the stream ends one script (ur_rtde keeps the link open).
                    if buf:
                        self._on_script(bytes(buf))
                        buf.clear()
                    continue
                if not chunk:
                    break
                buf.extend(chunk)
            if buf:
                self._on_script(bytes(buf))
        except OSError:
            pass
        finally:
            _close(sock)

    def _on_script(self, text: bytes) -> None:
        script = text.decode("utf-8", "replace")
        if self._silent:
            return
        if "def rtde_control" in script:
            log.info("rtde_control script received (%d bytes): program running", len(text))
            self._start_program()
        else:
            log.warning("script of %d bytes is not ur_rtde's control script: ignored", len(text))

    # -- control port (tests) --------------------------------------------------------------

    def _control_session(self, sock: socket.socket, peer: str) -> None:
        buf = b""
        try:
            while not self._stop.is_set():
                chunk = sock.recv(65536)
                if not chunk:
                    return
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    try:
                        reply = self._control(json.loads(line))
                    except Exception as err:  # any bad request becomes an error reply
                        reply = {"ok": False, "error": f"{type(err).__name__}: {err}"}
                    sock.sendall(json.dumps(reply).encode() + b"\n")
        except OSError:
            pass
        finally:
            _close(sock)

    def _control(self, req: dict[str, Any]) -> dict[str, Any]:
        cmd = req.get("cmd")
        now = time.monotonic()
        with self._lock:
            if cmd == "state":
                return {"ok": True, **self.state()}
            if cmd == "setpoints":
                return {"ok": True, "setpoints": list(self._setpoints)}
            if cmd == "clear_setpoints":
                self._setpoints = []
                return {"ok": True}
            if cmd == "set_q":
                self.joints.q = np.asarray(req["q"], dtype=np.float64)
                self.joints.halt()
                return {"ok": True}
            if cmd in ("pstop", "drop", "outage", "silence", "exit"):
                self._outage_s = float(req.get("refuse_s", 1.0))
                after_s = req.get("after_s")
                after_sp = req.get("after_setpoints")
                if after_s is None and after_sp is None:
                    self._fire(str(cmd))
                else:
                    self._triggers.append(
                        _Trigger(
                            str(cmd),
                            at_s=None if after_s is None else now + float(after_s),
                            after_setpoints=None if after_sp is None else int(after_sp),
                        )
                    )
                return {"ok": True}
            if cmd == "slow":
                self._reply_delay_s = float(req.get("reply_delay_s", 0.0))
                self._data_period_s = float(req.get("data_period_s", 0.0))
                return {"ok": True}
            if cmd == "normal":
                self._silent = False
                self._reply_delay_s = 0.0
                self._data_period_s = 0.0
                self._triggers = []
                return {"ok": True}
            if cmd == "shutdown":
                threading.Thread(target=self.stop, daemon=True).start()
                return {"ok": True}
        return {"ok": False, "error": f"unknown control command {cmd!r}"}

    def state(self) -> dict[str, Any]:
        with self._lock:
            return {
                "q": [float(v) for v in self.joints.q],
                "qd": [float(v) for v in self.joints.qd],
                "mode": self.joints.mode,
                "safety_mode": self._safety_mode,
                "program_running": self._program_running,
                "script_state": self._script_state,
                "n_setpoints": len(self._setpoints),
                "scripts_received": self._scripts_received,
                "rtde_clients": len(self._rtde_clients),
                "speed_fraction": self._speed_fraction,
                "silent": self._silent,
                "commands_seen": {str(k): v for k, v in self._commands_seen.items()},
            }


def _close_listener(srv: socket.socket) -> None:
    # close() alone leaves a socket that another thread blocks in accept() on still
    # listening (Linux); shutdown() wakes that accept and frees the port.
    try:
        srv.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    _close(srv)


def _close(sock: socket.socket) -> None:
    try:
        sock.close()
    except OSError:
        pass


# --------------------------------------------------------------------------------------------
# Running it as a process, and driving it from tests
# --------------------------------------------------------------------------------------------


def serve(
    config: URSimConfig,
    ready: Callable[[dict[str, Any]], None] | None = None,
    exit_with_parent: bool = False,
) -> None:
    """Run the emulator until SIGINT/SIGTERM, a control `shutdown` or (optionally) its parent
    process going away: a test run that crashes must not leave emulators holding ports."""
    emu = URControllerEmulator(config).start()
    if exit_with_parent:
        parent = os.getppid()

        def watch_parent() -> None:
            while not emu._stop.wait(0.5):
                if os.getppid() != parent:
                    emu.stop()

        threading.Thread(target=watch_parent, daemon=True).start()
    info = {
        "host": config.host,
        "rtde_port": config.rtde_port,
        "dashboard_port": config.dashboard_port,
        "script_port": config.script_port,
        "control_port": emu.control_port,
        "pid": os.getpid(),
    }
    if ready is not None:
        ready(info)

    def on_signal(signum: int, frame: object) -> None:
        emu.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    emu.wait()


def print_ready(info: dict[str, Any]) -> None:
    # The ready line is how a parent process learns the control port (see `URSimProcess`).
    print("URSIM_READY " + json.dumps(info), flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ursim", description=__doc__.splitlines()[0])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--rtde-port", type=int, default=30004)
    p.add_argument("--dashboard-port", type=int, default=29999)
    p.add_argument("--script-port", type=int, default=30003)
    p.add_argument("--control-port", type=int, default=0)
    p.add_argument("--pstop-unlock-delay-s", type=float, default=5.0)
    p.add_argument("--verbose", action="store_true")
    p.add_argument("--exit-with-parent", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="ursim %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    config = URSimConfig(
        host=args.host,
        rtde_port=args.rtde_port,
        dashboard_port=args.dashboard_port,
        script_port=args.script_port,
        control_port=args.control_port,
        pstop_unlock_delay_s=args.pstop_unlock_delay_s,
    )
    serve(config, print_ready, exit_with_parent=args.exit_with_parent)
    return 0


class URSimControl:
    """Client of the emulator's control port; every call is bounded by `timeout_s`."""

    def __init__(self, host: str, port: int, timeout_s: float = 2.0) -> None:
        self._sock = socket.create_connection((host, port), timeout=timeout_s)
        self._file = self._sock.makefile("rb")

    def call(self, cmd: str, **kwargs: Any) -> dict[str, Any]:
        self._sock.sendall(json.dumps({"cmd": cmd, **kwargs}).encode() + b"\n")
        line = self._file.readline()
        if not line:
            raise ConnectionError("ursim control port closed")
        reply: dict[str, Any] = json.loads(line)
        if not reply.get("ok"):
            raise RuntimeError(f"ursim control {cmd!r}: {reply.get('error')}")
        return reply

    def close(self) -> None:
        self._file.close()
        _close(self._sock)


class URSimProcess:
    """The emulator in a child process, started and waited for with bounded waits."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        pstop_unlock_delay_s: float = 0.0,
        startup_timeout_s: float = 10.0,
        extra_args: Sequence[str] = (),
    ) -> None:
        self.host = host
        cmd = [
            sys.executable,
            "-m",
            "drivers.sim.ursim",
            "--host",
            host,
            "--pstop-unlock-delay-s",
            str(pstop_unlock_delay_s),
            "--exit-with-parent",
            *extra_args,
        ]
        # stderr goes to a file: a pipe nobody reads would fill up and stall the emulator.
        self.log_file = tempfile.NamedTemporaryFile(prefix="ursim-", suffix=".log", delete=False)
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=self.log_file, start_new_session=True
        )
        self.info = self._wait_ready(startup_timeout_s)
        self.control = URSimControl(host, int(self.info["control_port"]))

    def _wait_ready(self, timeout_s: float) -> dict[str, Any]:
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout_s
        buf = b""
        fd = self.proc.stdout.fileno()
        while time.monotonic() < deadline:
            ready, _, _ = select.select([fd], [], [], 0.1)
            if ready:
                chunk = os.read(fd, 4096)
                if not chunk:
                    break
                buf += chunk
                for line in buf.split(b"\n"):
                    if line.startswith(b"URSIM_READY "):
                        info: dict[str, Any] = json.loads(line[len(b"URSIM_READY ") :])
                        return info
            if self.proc.poll() is not None:
                break
        err = self._stderr_tail()
        self.kill()
        raise RuntimeError(f"ursim did not start within {timeout_s} s: {err}")

    def log_text(self) -> str:
        """What the emulator logged so far (its stderr)."""
        with open(self.log_file.name, "rb") as f:
            return f.read().decode("utf-8", "replace")

    def _stderr_tail(self) -> str:
        return self.log_text()[-2000:]

    def kill(self) -> None:
        """SIGKILL: the controller vanishes without closing anything cleanly."""
        if self.proc.poll() is None:
            self.proc.kill()
        try:
            self.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            pass

    def close(self) -> None:
        try:
            self.control.close()
        except OSError:
            pass
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                self.kill()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self.log_file.close()
        os.unlink(self.log_file.name)


if __name__ == "__main__":
    raise SystemExit(main())

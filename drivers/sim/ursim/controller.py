"""`URControllerEmulator`: the servers, register interpreter, joint sim and fault injection.

Everything runs in threads of this process: one acceptor per port, one reader per client and
one 500 Hz tick that steps the joints and writes the data packages.

This module stays over 500 lines: it is one class whose single lock guards the whole
controller state (registers, program and safety state, joints, clients, triggers) that
every server session and the tick read and change; the wire format, the script protocol,
the joint model and the process plumbing live in their own modules.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.sim.ursim.config import URSimConfig
from drivers.sim.ursim.joint_model import FloatArray, JointSim
from drivers.sim.ursim.rtde import (
    RTDE_CONTROL_PACKAGE_PAUSE,
    RTDE_CONTROL_PACKAGE_SETUP_INPUTS,
    RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS,
    RTDE_CONTROL_PACKAGE_START,
    RTDE_DATA_PACKAGE,
    RTDE_GET_URCONTROL_VERSION,
    RTDE_REQUEST_PROTOCOL_VERSION,
    RTDE_TEXT_MESSAGE,
    close_listener,
    close_socket,
    listen,
    pack_values,
    parse_names,
    recv_exact,
    rtde_frame,
    unpack_values,
    variable_type,
)
from drivers.sim.ursim.script import (
    CMD_GET_STEPTIME,
    CMD_IS_STEADY,
    CMD_MOVEJ,
    CMD_NONE,
    CMD_PROTECTIVE_STOP,
    CMD_SERVO_STOP,
    CMD_SERVOJ,
    CMD_SPEED_STOP,
    CMD_SPEEDJ,
    CMD_STOP_SCRIPT,
    CMD_STOPJ,
    CMD_STOPL,
    NOOP_CMDS,
    REALTIME_CMDS,
    SCRIPT_DONE,
    SCRIPT_EXECUTING,
    SCRIPT_READY,
)
from drivers.ur.constants import (
    ROBOT_MODE_RUNNING,
    ROBOT_STATUS_POWER_ON,
    ROBOT_STATUS_PROGRAM_RUNNING,
    RUNTIME_PLAYING,
    RUNTIME_STOPPED,
    SAFETY_MODE_NORMAL,
    SAFETY_MODE_PROTECTIVE_STOP,
    SAFETY_STATUS_NORMAL,
    SAFETY_STATUS_PROTECTIVE_STOPPED,
)

log = logging.getLogger("rebar.ursim")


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
        #: Notified with every recorded servoj setpoint (the control port's `wait_setpoints`).
        self._setpoint_added = threading.Condition(self._lock)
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
        srv = listen(self.config.host, port)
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
            close_listener(srv)
        self.drop_connections()

    def wait(self) -> None:
        while not self._stop.wait(0.2):
            pass

    def wait_stop(self, timeout_s: float) -> bool:
        """Whether the emulator stopped within `timeout_s`."""
        return self._stop.wait(timeout_s)

    def outage(self, refuse_s: float) -> None:
        """Drop every link and refuse connections for `refuse_s` (a controller reboot)."""
        with self._lock:
            servers = [s for s in self._servers if self._endpoints[s][2] != "control"]
            for srv in servers:
                self._servers.remove(srv)
        endpoints = [self._endpoints.pop(srv) for srv in servers]
        for srv in servers:
            close_listener(srv)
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
            close_socket(s)

    # -- RTDE ------------------------------------------------------------------------------

    def _rtde_session(self, sock: socket.socket, peer: str) -> None:
        client = _RtdeClient(sock=sock, peer=peer)
        with self._lock:
            self._rtde_clients.append(client)
        try:
            while not self._stop.is_set():
                size, kind = struct.unpack(">HB", recv_exact(sock, 3))
                payload = recv_exact(sock, size - 3) if size > 3 else b""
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
            close_socket(sock)

    def _rtde_handle(self, client: _RtdeClient, kind: int, payload: bytes) -> bytes | None:
        if kind == RTDE_REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", payload[:2])
            return rtde_frame(kind, struct.pack(">B", 1 if version in (1, 2) else 0))
        if kind == RTDE_GET_URCONTROL_VERSION:
            return rtde_frame(kind, struct.pack(">IIII", *self.config.controller_version))
        if kind == RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS:
            (frequency_hz,) = struct.unpack(">d", payload[:8])
            names = parse_names(payload[8:])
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
            names = parse_names(payload)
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
            values = unpack_values(types, payload[1:])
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
            self._setpoint_added.notify_all()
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
                        struct.pack(">B", 1) + pack_values(client.output_types, values),
                    )
                    with client.send_lock:
                        client.sock.sendall(frame)
                except (OSError, struct.error) as err:
                    log.info("rtde %s: send failed (%s): dropping the client", client.peer, err)
                    close_socket(client.sock)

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
            close_socket(sock)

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
            close_socket(sock)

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
            close_socket(sock)

    def _control(self, req: dict[str, Any]) -> dict[str, Any]:
        cmd = req.get("cmd")
        now = time.monotonic()
        with self._lock:
            if cmd == "state":
                return {"ok": True, **self.state()}
            if cmd == "setpoints":
                return {"ok": True, "setpoints": list(self._setpoints)}
            if cmd == "wait_setpoints":
                # Blocks this control connection (not the controller) until the count is
                # reached: tests order events on what the controller received, not on sleeps.
                n = int(req["n"])
                reached = self._setpoint_added.wait_for(
                    lambda: len(self._setpoints) >= n, float(req.get("timeout_s", 10.0))
                )
                return {"ok": True, "reached": bool(reached), "n_setpoints": len(self._setpoints)}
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

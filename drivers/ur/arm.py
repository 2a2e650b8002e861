"""`URArm`: the UR arm driver (registry name `ur_rtde`), its ur_rtde objects in a worker process."""

from __future__ import annotations

import logging
import multiprocessing
import threading
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import Any

import numpy as np

from drivers.errors import (
    ConnectionLost,
    DeviceFault,
    DeviceTimeout,
    NotConnected,
    ProtectiveStop,
)
from drivers.interfaces import ArmDriver, ArmStatus, ExecutionResult, FloatArray, JointState
from drivers.ur.config import URArmConfig
from drivers.ur.worker import STATE_METHODS, WORKER_ERRORS, worker_main
from motion.types import JointTrajectory
from rebar_common.errors import DriverError

log = logging.getLogger("rebar.drivers.ur")


class URArm(ArmDriver):
    """A UR e-Series arm whose ur_rtde objects live in a worker process.

    Why a process: ur_rtde 1.6.5 holds the GIL in calls that can block without limit
    (constructors against a silent host, its own reconnects), and crashed the process here
    (SIGSEGV) in its background reconnect after a lost link. In a worker, every call is
    bounded from outside: a call that does not answer in time kills the worker and raises
    `DeviceTimeout`; a worker that dies raises `ConnectionLost`. The servo loop itself runs in
    the worker (one IPC hop per trajectory, not per 2 ms sample). `stop()` reaches a running
    stream through a shared event, without waiting for the pipe.
    """

    def __init__(self, config: URArmConfig) -> None:
        self.config = config
        self._ctx = multiprocessing.get_context("spawn")
        self._proc: BaseProcess | None = None
        self._conn: Connection | None = None
        self._state_conn: Connection | None = None
        #: The stop generation, shared with the worker: stop() bumps it here, so a stream
        #: or move in the worker sees it without waiting for the pipe.
        self._stop_counter = self._ctx.Value("q", 0)
        self._call_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._idle = threading.Event()
        self._idle.set()
        self._executing = False
        self._connected = False
        self._lost_reason = ""

    # -- worker plumbing -------------------------------------------------------------------

    def _spawn(self) -> None:
        self._kill()
        parent, child = self._ctx.Pipe()
        state_parent, state_child = self._ctx.Pipe()
        proc = self._ctx.Process(
            target=worker_main,
            args=(child, state_child, self.config, self._stop_counter),
            name=f"ur-worker-{self.config.host}",
            daemon=True,
        )
        proc.start()
        child.close()
        state_child.close()
        self._proc, self._conn, self._state_conn = proc, parent, state_parent

    def _kill(self) -> None:
        proc, conn, state_conn = self._proc, self._conn, self._state_conn
        self._proc = self._conn = self._state_conn = None
        self._connected = False
        for c in (conn, state_conn):
            if c is not None:
                c.close()
        if proc is not None:
            if proc.is_alive():
                proc.kill()
            proc.join(timeout=2.0)

    def _call(self, method: str, *args: Any, timeout_s: float, **kwargs: Any) -> Any:
        state = method in STATE_METHODS
        with self._state_lock if state else self._call_lock:
            conn, proc = (self._state_conn if state else self._conn), self._proc
            if conn is None or proc is None:
                if self._lost_reason:
                    raise ConnectionLost(f"UR {self.config.host}: link lost ({self._lost_reason})")
                raise NotConnected(f"UR {self.config.host}: not connected (call connect() first)")
            try:
                conn.send((method, args, kwargs))
                if not conn.poll(timeout_s):
                    self._lost_reason = f"{method} did not return within {timeout_s:.3g} s"
                    self._kill()
                    raise DeviceTimeout(
                        f"UR {self.config.host}: {method} did not return within "
                        f"{timeout_s:.3g} s; the ur_rtde worker was killed"
                    )
                reply = conn.recv()
            except (EOFError, OSError, BrokenPipeError):
                code = proc.exitcode
                self._lost_reason = f"ur_rtde worker died (exit code {code})"
                self._kill()
                raise ConnectionLost(
                    f"UR {self.config.host}: the ur_rtde worker died during {method} "
                    f"(exit code {code})"
                ) from None
        if reply[0] == "ok":
            self._connected = bool(reply[2])
            return reply[1]
        _, name, message, executed, connected = reply
        self._connected = bool(connected)
        if not connected and name in ("ConnectionLost", "DeviceTimeout"):
            self._lost_reason = message
        cls = WORKER_ERRORS.get(name, DeviceFault)
        if cls in (ConnectionLost, DeviceTimeout, DeviceFault, ProtectiveStop):
            raise cls(message, executed=executed)
        raise cls(message)

    def _budget_connect_s(self) -> float:
        c = self.config
        backoff = sum(c.reconnect_backoff_s * 2.0**i for i in range(c.reconnect_attempts - 1))
        # ur_rtde itself waits up to 5 s for its script to start, per attempt.
        return c.reconnect_attempts * (c.connect_timeout_s + 6.0) + backoff + 5.0

    # -- lifecycle -------------------------------------------------------------------------

    def connect(self) -> None:
        self._lost_reason = ""
        self._spawn()
        try:
            self._call("connect", timeout_s=self._budget_connect_s())
        except Exception:
            self._kill()
            self._lost_reason = ""  # never connected: later calls raise NotConnected
            raise

    def reconnect(self) -> None:
        """A fresh worker and a fresh link (bounded by the connect attempts)."""
        self._kill()
        self.connect()

    def close(self) -> None:
        try:
            if self._conn is not None and self._connected:
                self._call("close", timeout_s=3.0)
                if self._proc is not None:
                    self._proc.join(timeout=2.0)
        except Exception as err:  # close() never raises
            log.warning("UR %s: error while closing: %s", self.config.host, err)
        finally:
            self._kill()
            self._lost_reason = ""

    @property
    def is_connected(self) -> bool:
        return self._proc is not None and self._proc.is_alive() and self._connected

    @property
    def n_joints(self) -> int:
        return 6

    # -- commands --------------------------------------------------------------------------

    def joint_state(self, timeout_s: float | None = None) -> JointState:
        budget = self.config.timeout_s if timeout_s is None else timeout_s
        state: JointState = self._call("joint_state", budget, timeout_s=budget + 1.0)
        return state

    def safety_mode(self) -> str:
        mode: str = self._call("safety_mode", timeout_s=self.config.timeout_s + 1.0)
        return mode

    def robot_mode(self) -> str:
        mode: str = self._call("robot_mode", timeout_s=self.config.timeout_s + 1.0)
        return mode

    @property
    def stop_generation(self) -> int:
        with self._stop_counter.get_lock():
            return int(self._stop_counter.value)

    def execute(
        self,
        trajectory: JointTrajectory,
        timeout_s: float | None = None,
        *,
        stop_generation: int | None = None,
    ) -> ExecutionResult:
        generation = self.stop_generation if stop_generation is None else int(stop_generation)
        c = self.config
        budget = (
            trajectory.duration_s + c.settle_timeout_s + c.timeout_margin_s
            if timeout_s is None
            else timeout_s
        )
        result: ExecutionResult = self._run(
            "execute", trajectory, timeout_s, budget=budget, stop_generation=generation
        )
        return result

    def move_to(
        self,
        q_rad: FloatArray,
        timeout_s: float | None = None,
        *,
        stop_generation: int | None = None,
    ) -> JointState:
        """Point-to-point moveJ (see `URLink.move_to`)."""
        generation = self.stop_generation if stop_generation is None else int(stop_generation)
        budget = 60.0 if timeout_s is None else timeout_s
        state: JointState = self._run(
            "move_to", np.asarray(q_rad), timeout_s, budget=budget, stop_generation=generation
        )
        return state

    def _run(self, method: str, *args: Any, budget: float, **kwargs: Any) -> Any:
        self._idle.clear()
        self._executing = True
        try:
            # The worker bounds the motion itself; the extra seconds only catch a hung worker.
            return self._call(
                method, *args, timeout_s=budget + self.config.timeout_s + 2.0, **kwargs
            )
        finally:
            self._executing = False
            self._idle.set()

    def stop(self) -> bool:
        try:
            with self._stop_counter.get_lock():
                self._stop_counter.value += 1
            if not self.is_connected:
                return False
            if self._executing:
                if not self._idle.wait(self.config.timeout_s + 1.0):
                    return False
            confirmed: bool = self._call("stop", timeout_s=self.config.timeout_s + 2.0)
            return confirmed
        except Exception as err:  # stop() never raises
            log.warning("UR %s: stop failed: %s", self.config.host, err)
            return False

    def status(self) -> ArmStatus:
        if not self.is_connected:
            return ArmStatus(
                connected=False,
                protective_stop=False,
                executing=False,
                message=self._lost_reason or "not connected",
            )
        try:
            st: ArmStatus = self._call("status", timeout_s=self.config.timeout_s + 1.0)
            return st
        except DriverError as err:
            return ArmStatus(
                connected=False, protective_stop=False, executing=False, message=str(err)
            )

    def clear_fault(self) -> None:
        c = self.config
        self._call(
            "clear_fault", timeout_s=c.clear_fault_timeout_s + c.program_start_timeout_s + 3.0
        )

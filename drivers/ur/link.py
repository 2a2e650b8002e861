"""`URLink`: the ur_rtde objects driven in this process (what `URArm`'s worker process runs).

Inside the worker the same care applies to every blocking library call (servoStop, stopJ,
stopScript): ur_rtde's `sendCommand` reconnects silently when it finds the link down and
waits up to minutes for a script that no longer answers. So before such a call `URLink`
checks that both RTDE links are up and the controller's data is fresh, and after a lost link
it never calls into the library again.

Streaming. A sampled `JointTrajectory` is streamed with one `servoJ(q, t=period)` per sample,
paced by `initPeriod`/`waitPeriod` at the controller period (the trajectory period must be a
whole multiple of it). Before each sample the driver checks the stop request, the links, the
data freshness and the safety mode, so a protective stop or a lost link ends the stream
within a sample and is raised as a typed error carrying what ran.

This module stays over 500 lines: it is one class, the only owner of the ur_rtde objects,
and its lifecycle, link-health checks, streaming loop and recovery all guard the same
library state (`_lost`, `_io_lock`, the freshness stamp); splitting them would spread that
invariant over several files.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import threading
import time
from typing import Any

import numpy as np

from drivers.errors import (
    ConnectionLost,
    DeviceFault,
    DeviceTimeout,
    DriverConfigError,
    LimitExceeded,
    NotConnected,
    ProtectiveStop,
)
from drivers.interfaces import (
    ArmDriver,
    ArmStatus,
    ExecutionResult,
    FloatArray,
    JointState,
    check_trajectory,
    require_finite,
)
from drivers.ur.config import URArmConfig
from drivers.ur.constants import (
    ROBOT_MODE_RUNNING,
    ROBOT_MODES,
    SAFETY_MODE_NORMAL,
    SAFETY_MODE_PROTECTIVE_STOP,
    SAFETY_MODE_REDUCED,
    SAFETY_MODES,
)
from drivers.ur.dashboard import DashboardLink
from drivers.ur.precheck import precheck
from motion.types import JointTrajectory

log = logging.getLogger("rebar.drivers.ur")

#: ur_rtde objects of lost links, never destroyed (see `URLink._bury`).
_BROKEN_LINKS: list[tuple[Any, Any]] = []

#: What the receive interface subscribes to (a short recipe keeps the 500 Hz packets small).
RECEIVE_VARIABLES = [
    "timestamp",
    "actual_q",
    "actual_qd",
    "target_q",
    "robot_mode",
    "safety_mode",
    "safety_status_bits",
    "robot_status_bits",
    "runtime_state",
    "speed_scaling",
    "target_speed_fraction",
]


def _connected(obj: Any) -> bool:
    try:
        return bool(obj.isConnected())
    except RuntimeError:
        return False


def _import_ur_rtde() -> tuple[Any, Any]:
    try:
        import rtde_control
        import rtde_receive
    except ImportError as err:
        raise DriverConfigError(
            f"arm driver 'ur_rtde' needs the ur-rtde package (modules rtde_control, "
            f"rtde_receive): {err}"
        ) from None
    return rtde_control, rtde_receive


class URLink(ArmDriver):
    """The UR arm driven in this process (what `URArm`'s worker process runs).

    Usable directly where a crash of ur_rtde may take the caller down with it (tools,
    debugging); the service uses `URArm`.
    """

    def __init__(self, config: URArmConfig, stop_counter: Any = None) -> None:
        self.config = config
        self._ctrl: Any = None
        self._recv: Any = None
        self._dash: DashboardLink | None = None
        self._lost = False
        self._lost_reason = ""
        self._executing = False
        #: The stop generation, bumped by every stop(): a multiprocessing Value shared with
        #: the parent when the parent process owns the stop (URArm), else a local one.
        self._stop_counter: Any = (
            stop_counter if stop_counter is not None else multiprocessing.Value("q", 0)
        )
        # The parent bumps a shared counter itself before it asks the worker to stop.
        self._owns_stop_counter = stop_counter is None
        self._stopped_ok = threading.Event()
        self._io_lock = threading.RLock()
        self._last_stamp = -1.0
        self._last_stamp_wall_s = 0.0

    # -- lifecycle -------------------------------------------------------------------------

    def connect(self) -> None:
        """Pre-check, then build the ur_rtde objects; bounded retries with backoff."""
        c = self.config
        last: Exception | None = None
        for attempt in range(c.reconnect_attempts):
            if attempt:
                delay = c.reconnect_backoff_s * 2 ** (attempt - 1)
                log.warning("UR %s: connect attempt %d in %.2f s", c.host, attempt + 1, delay)
                time.sleep(delay)
            try:
                self._connect_once()
                return
            except (DeviceTimeout, ConnectionLost) as err:
                last = err
                log.error("UR %s: connect attempt %d failed: %s", c.host, attempt + 1, err)
        if last is None:  # URArmConfig refuses reconnect_attempts < 1
            raise DriverConfigError(
                f"URArmConfig.reconnect_attempts={c.reconnect_attempts!r}: expected >= 1"
            )
        raise last

    def reconnect(self) -> None:
        """Drop whatever is left of the old link and connect again (bounded)."""
        self._release(stop_script=False)
        self.connect()

    def _connect_once(self) -> None:
        c = self.config
        self._release(stop_script=False)
        precheck(c.host, c.rtde_port, c.dashboard_port, c.connect_timeout_s)
        rtde_control, rtde_receive = _import_ur_rtde()
        frequency_hz = 1.0 / c.controller_period_s
        try:
            recv = rtde_receive.RTDEReceiveInterface(c.host, frequency_hz, RECEIVE_VARIABLES)
            ctrl = rtde_control.RTDEControlInterface(c.host, frequency_hz)
        except RuntimeError as err:
            raise ConnectionLost(f"UR {c.host}: ur_rtde could not connect: {err}") from None
        self._recv, self._ctrl = recv, ctrl
        self._dash = DashboardLink(c.host, c.dashboard_port, c.connect_timeout_s)
        self._lost = False
        self._lost_reason = ""
        self._last_stamp = -1.0
        self._wait_fresh(c.connect_timeout_s)
        log.info(
            "UR %s: connected (robot mode %s, safety mode %s)",
            c.host,
            self.robot_mode(),
            self.safety_mode(),
        )

    def close_for_exit(self) -> None:
        """Stop the control script and leave the sockets to the process exit (worker only).

        Saves the destructors' fixed 0.5 s waits; the kernel closes the links just as well.
        """
        try:
            if self._ctrl is not None and not self._lost and self._link_ok():
                self._ctrl.stopScript()
        except RuntimeError as err:
            log.warning("UR %s: stopScript failed: %s", self.config.host, err)
        if self._dash is not None:
            self._dash.close()

    def close(self) -> None:
        try:
            self._release(stop_script=True)
        except Exception as err:  # close() never raises
            log.warning("UR %s: error while closing: %s", self.config.host, err)

    def _release(self, stop_script: bool) -> None:
        with self._io_lock:
            ctrl, recv, dash = self._ctrl, self._recv, self._dash
            healthy = ctrl is not None and not self._lost and self._link_ok()
            self._ctrl = self._recv = None
            self._dash = None
        if ctrl is not None and stop_script and healthy:
            try:
                ctrl.stopScript()
            except RuntimeError as err:
                log.warning("UR %s: stopScript failed: %s", self.config.host, err)
        if ctrl is not None and healthy:
            # A healthy link: dropping the last reference runs the C++ destructors, which
            # disconnect once (an explicit disconnect() first would wait 0.5 s twice).
            del ctrl, recv
        elif ctrl is not None:
            self._bury(ctrl, recv)
        if dash is not None:
            dash.close()

    def _bury(self, ctrl: Any, recv: Any) -> None:
        """Retire the ur_rtde objects of a lost link without crashing the process.

        After a lost link ur_rtde 1.6.5 reconnects from its own receive thread, and
        disconnect()ing or destroying the object around that time crashes the process
        (observed here: SIGSEGV in disconnect(), even after isConnected() turned false).
        So such objects are never touched again and never destroyed: an extra reference
        keeps even interpreter shutdown from running their destructors. Their thread ends
        by itself once its own reconnect fails; if it succeeds, the object keeps a link open
        and may upload its control script again, which is logged.
        """
        deadline = time.monotonic() + self.config.bury_timeout_s
        while time.monotonic() < deadline and _connected(ctrl):
            time.sleep(0.01)
        if _connected(ctrl):
            log.error(
                "UR %s: ur_rtde reconnected the lost link on its own; its objects are "
                "abandoned and may upload the control script again",
                self.config.host,
            )
        for obj in (ctrl, recv):
            ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))
        _BROKEN_LINKS.append((ctrl, recv))

    @property
    def is_connected(self) -> bool:
        return self._ctrl is not None and not self._lost and self._link_ok()

    @property
    def n_joints(self) -> int:
        return 6

    # -- link health -----------------------------------------------------------------------

    def _link_ok(self) -> bool:
        try:
            return bool(self._ctrl.isConnected()) and bool(self._recv.isConnected())
        except (RuntimeError, AttributeError):
            return False

    def _check_link(self) -> None:
        if self._ctrl is None:
            raise NotConnected(f"UR {self.config.host}: not connected (call connect() first)")
        if self._lost:
            raise ConnectionLost(f"UR {self.config.host}: link lost ({self._lost_reason})")
        if not self._link_ok():
            self._mark_lost("RTDE connection closed")
            raise ConnectionLost(f"UR {self.config.host}: RTDE connection closed")

    def _mark_lost(self, reason: str) -> None:
        if not self._lost:
            log.error("UR %s: link lost: %s", self.config.host, reason)
        self._lost = True
        self._lost_reason = reason

    def _fresh_age_s(self) -> float:
        """Seconds since the controller's timestamp last advanced."""
        stamp = float(self._recv.getTimestamp())
        now = time.monotonic()
        if stamp != self._last_stamp:
            self._last_stamp = stamp
            self._last_stamp_wall_s = now
            return 0.0
        return now - self._last_stamp_wall_s

    def _is_fresh(self) -> bool:
        return self._fresh_age_s() <= self.config.stale_timeout_s

    def _wait_fresh(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        first = float(self._recv.getTimestamp())
        while float(self._recv.getTimestamp()) == first:
            if not self._link_ok():
                self._mark_lost("RTDE connection closed")
                raise ConnectionLost(f"UR {self.config.host}: RTDE connection closed")
            if time.monotonic() > deadline:
                raise DeviceTimeout(
                    f"UR {self.config.host}: controller data did not advance within "
                    f"{timeout_s:.3g} s"
                )
            time.sleep(self.config.controller_period_s)
        self._fresh_age_s()

    def _check_alive(self) -> None:
        """The link is up and the controller still answers; else mark the link lost."""
        self._check_link()
        if not self._is_fresh():
            self._mark_lost("controller stopped answering")
            raise DeviceTimeout(
                f"UR {self.config.host}: no controller data for more than "
                f"{self.config.stale_timeout_s} s"
            )

    # -- state -----------------------------------------------------------------------------

    def joint_state(self, timeout_s: float | None = None) -> JointState:
        self._check_link()
        budget = self.config.timeout_s if timeout_s is None else timeout_s
        if not self._is_fresh():
            try:
                self._wait_fresh(budget)
            except DeviceTimeout:
                self._mark_lost("controller stopped answering")
                raise
        return JointState(
            q_rad=np.asarray(self._recv.getActualQ(), dtype=np.float64),
            qd_rad_s=np.asarray(self._recv.getActualQd(), dtype=np.float64),
            stamp_s=float(self._recv.getTimestamp()),
        )

    def safety_mode(self) -> str:
        self._check_link()
        return SAFETY_MODES.get(int(self._recv.getSafetyMode()), "UNKNOWN")

    def robot_mode(self) -> str:
        self._check_link()
        return ROBOT_MODES.get(int(self._recv.getRobotMode()), "UNKNOWN")

    def _protective_stopped(self) -> bool:
        return int(self._recv.getSafetyMode()) == SAFETY_MODE_PROTECTIVE_STOP or bool(
            self._recv.isProtectiveStopped()
        )

    def _blocking_fault(self) -> str:
        """A safety or robot mode in which the arm cannot move, or ""."""
        safety = int(self._recv.getSafetyMode())
        if safety not in (SAFETY_MODE_NORMAL, SAFETY_MODE_REDUCED):
            return f"safety mode {SAFETY_MODES.get(safety, safety)}"
        robot = int(self._recv.getRobotMode())
        if robot != ROBOT_MODE_RUNNING:
            return f"robot mode {ROBOT_MODES.get(robot, robot)}"
        return ""

    def status(self) -> ArmStatus:
        if self._ctrl is None or self._lost or not self._link_ok():
            return ArmStatus(
                connected=False,
                protective_stop=False,
                executing=self._executing,
                message=self._lost_reason or "not connected",
            )
        pstop = self._protective_stopped()
        return ArmStatus(
            connected=True,
            protective_stop=pstop,
            executing=self._executing,
            message=(
                f"robot mode {self.robot_mode()}, safety mode {self.safety_mode()}, "
                f"program {'running' if self._ctrl.isProgramRunning() else 'stopped'}"
            ),
        )

    # -- motion ----------------------------------------------------------------------------

    def _steps_per_sample(self, period_s: float) -> int:
        ratio = period_s / self.config.controller_period_s
        steps = round(ratio)
        if steps < 1 or abs(ratio - steps) > 1e-6:
            raise LimitExceeded(
                f"trajectory period {period_s} s is not a whole multiple of the controller "
                f"period {self.config.controller_period_s} s"
            )
        return steps

    def _ready_to_move(self, what: str) -> None:
        self._check_alive()
        fault = self._blocking_fault()
        if self._protective_stopped():
            raise ProtectiveStop(
                f"UR {self.config.host}: in a protective stop: clear_fault() before {what}"
            )
        if fault:
            raise DeviceFault(f"UR {self.config.host}: cannot {what} in {fault}")
        if not self._ctrl.isProgramRunning():
            raise DeviceFault(
                f"UR {self.config.host}: the control script is not running: clear_fault() "
                f"restarts it"
            )

    @property
    def stop_generation(self) -> int:
        with self._stop_counter.get_lock():
            return int(self._stop_counter.value)

    def _stopped_since(self, generation: int) -> bool:
        with self._stop_counter.get_lock():
            return int(self._stop_counter.value) != generation

    def _bump_stop(self) -> None:
        with self._stop_counter.get_lock():
            self._stop_counter.value += 1

    def execute(
        self,
        trajectory: JointTrajectory,
        timeout_s: float | None = None,
        *,
        stop_generation: int | None = None,
    ) -> ExecutionResult:
        generation = self.stop_generation if stop_generation is None else int(stop_generation)
        self._check_link()
        self._ready_to_move(f"executing {trajectory.label!r}")
        q_now = np.asarray(self._recv.getActualQ(), dtype=np.float64)
        try:
            check_trajectory(trajectory, self.config.limits, q_now)
        except LimitExceeded as err:
            log.error("UR %s: refused trajectory: %s", self.config.host, err)
            raise
        steps = self._steps_per_sample(trajectory.period_s)
        combined = float(self._recv.getSpeedScaling()) * float(self._recv.getTargetSpeedFraction())
        if combined < 0.999:
            log.warning(
                "UR %s: controller speed scaling is %.2f: servoJ streaming will lag",
                self.config.host,
                combined,
            )
        c = self.config
        period_s = trajectory.period_s
        budget_s = (
            trajectory.duration_s + c.settle_timeout_s + c.timeout_margin_s
            if timeout_s is None
            else timeout_s
        )
        wall_deadline = time.monotonic() + budget_s
        n = trajectory.n_samples
        sent: list[FloatArray] = []
        measured: list[FloatArray] = []
        stamps: list[float] = []

        def result(completed: bool, reason: str) -> ExecutionResult:
            return ExecutionResult.from_samples(
                trajectory, period_s, sent, measured, stamps, completed, reason
            )

        def abort_reason() -> ExecutionResult | None:
            """Raise for a fault, return a result for a stop request, None to go on."""
            if not self._link_ok():
                self._mark_lost("RTDE connection closed during a trajectory")
                raise ConnectionLost(
                    f"UR {c.host}: link lost after {len(sent)} of {n} samples of "
                    f"{trajectory.label!r}",
                    executed=result(False, "connection_lost"),
                )
            if not self._is_fresh():
                self._mark_lost("controller stopped answering")
                raise DeviceTimeout(
                    f"UR {c.host}: no controller data for {c.stale_timeout_s} s after "
                    f"{len(sent)} of {n} samples",
                    executed=result(False, "timeout"),
                )
            if self._protective_stopped():
                log.error("UR %s: protective stop after %d of %d samples", c.host, len(sent), n)
                raise ProtectiveStop(
                    f"UR {c.host}: protective stop after {len(sent)} of {n} samples of "
                    f"{trajectory.label!r}",
                    executed=result(False, "protective_stop"),
                )
            fault = self._blocking_fault()
            if fault:
                raise DeviceFault(
                    f"UR {c.host}: {fault} after {len(sent)} of {n} samples",
                    executed=result(False, "fault"),
                )
            if time.monotonic() > wall_deadline:
                self._stop_servo()
                raise DeviceTimeout(
                    f"UR {c.host}: trajectory {trajectory.label!r} overran its {budget_s:.3g} s "
                    "budget",
                    executed=result(False, "timeout"),
                )
            if self._stopped_since(generation):
                self._stop_servo()
                return result(False, "stopped")
            return None

        self._stopped_ok.clear()
        self._executing = True
        try:
            with self._io_lock:
                t0_s = time.monotonic()
                for k in range(n):
                    for step in range(steps):
                        t_cycle = self._ctrl.initPeriod()
                        if step == 0:
                            stopped = abort_reason()
                            if stopped is not None:
                                return stopped
                            q_k = trajectory.q_rad[k]
                            ok = self._ctrl.servoJ(
                                [float(v) for v in q_k],
                                0.5,
                                0.5,
                                period_s,
                                c.servo_lookahead_time_s,
                                c.servo_gain,
                            )
                            if not ok:
                                # servoJ refuses when the script stopped or the link broke;
                                # the state that says which can trail by a few packets.
                                why_deadline = time.monotonic() + c.stale_timeout_s
                                while time.monotonic() < why_deadline:
                                    stopped = abort_reason()
                                    if stopped is not None:
                                        return stopped
                                    time.sleep(c.controller_period_s)
                                raise DeviceFault(
                                    f"UR {c.host}: servoJ refused after {len(sent)} of {n} "
                                    "samples (control script not running)",
                                    executed=result(False, "fault"),
                                )
                            sent.append(q_k.copy())
                            measured.append(np.asarray(self._recv.getActualQ(), dtype=np.float64))
                            # The nominal send time: the loop holds the controller schedule.
                            stamps.append(t0_s + k * period_s)
                        self._ctrl.waitPeriod(t_cycle)
                self._settle(trajectory.q_rad[-1], result)
                self._stop_servo()
                return result(True, "")
        finally:
            self._executing = False
            self._stopped_ok.set()

    def _settled_on(self, q_goal: FloatArray) -> tuple[bool, float]:
        """Whether the measured joints rest on `q_goal` (within the settle tolerances),
        and the largest joint error (rad)."""
        c = self.config
        q = np.asarray(self._recv.getActualQ(), dtype=np.float64)
        qd = np.asarray(self._recv.getActualQd(), dtype=np.float64)
        err = float(np.abs(q - q_goal).max())
        return (
            err <= c.settle_tolerance_rad and np.abs(qd).max() <= c.settle_speed_tolerance_rad_s
        ), err

    def _settle(self, q_goal: FloatArray, result: Any) -> None:
        """Wait until the arm rests on the last sample (bounded)."""
        c = self.config
        deadline = time.monotonic() + c.settle_timeout_s
        while True:
            self._check_alive_executing(result)
            settled, err = self._settled_on(q_goal)
            if settled:
                return
            if time.monotonic() > deadline:
                self._stop_servo()
                raise DeviceTimeout(
                    f"UR {c.host}: the arm did not settle on the last sample within "
                    f"{c.settle_timeout_s} s (error {err:.2e} rad)",
                    executed=result(False, "timeout"),
                )
            time.sleep(c.controller_period_s)

    def _check_alive_executing(self, result: Any) -> None:
        try:
            self._check_alive()
        except ConnectionLost as err:
            raise ConnectionLost(str(err), executed=result(False, "connection_lost")) from None
        except DeviceTimeout as err:
            raise DeviceTimeout(str(err), executed=result(False, "timeout")) from None
        if self._protective_stopped():
            raise ProtectiveStop(
                f"UR {self.config.host}: protective stop while settling",
                executed=result(False, "protective_stop"),
            )

    def _stop_servo(self) -> bool:
        """servoStop, only when the library call cannot hang (see the module docstring)."""
        if not (self._link_ok() and self._is_fresh() and self._ctrl.isProgramRunning()):
            return False
        try:
            return bool(self._ctrl.servoStop(self.config.stop_accel_rad_s2))
        except RuntimeError as err:
            log.warning("UR %s: servoStop failed: %s", self.config.host, err)
            return False

    def move_to(
        self,
        q_rad: FloatArray,
        timeout_s: float | None = None,
        *,
        stop_generation: int | None = None,
    ) -> JointState:
        """Point-to-point moveJ to `q_rad` at the configured speed times `speed_scaling`.

        Runs the move asynchronously on the controller and watches it from here, so a
        protective stop, a lost link, `stop()` and the timeout all end it. A stop since
        `stop_generation` ends it before the moveJ is sent.
        """
        generation = self.stop_generation if stop_generation is None else int(stop_generation)
        self._check_link()
        self._ready_to_move("moveJ")
        c = self.config
        target = np.asarray([require_finite("q_rad", float(v)) for v in q_rad], dtype=np.float64)
        lim = c.limits
        if target.shape != (self.n_joints,):
            raise LimitExceeded(f"moveJ target has {target.shape[0]} joints: the arm has 6")
        if np.any(target < np.asarray(lim.q_min_rad)) or np.any(target > np.asarray(lim.q_max_rad)):
            raise LimitExceeded(
                f"moveJ target {np.round(target, 4).tolist()} is outside the limits"
            )
        speed = min(c.movej_speed_rad_s * c.speed_scaling, min(lim.qd_max_rad_s))
        accel = c.movej_accel_rad_s2 * c.speed_scaling
        q0 = np.asarray(self._recv.getActualQ(), dtype=np.float64)
        dist = float(np.abs(target - q0).max())
        expected_s = dist / speed + speed / accel
        budget = expected_s + c.timeout_margin_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + budget
        self._executing = True
        try:
            with self._io_lock:
                if self._stopped_since(generation):
                    log.warning("UR %s: moveJ refused, a stop came first", c.host)
                    return self.joint_state()
                if not self._ctrl.moveJ([float(v) for v in target], speed, accel, True):
                    raise DeviceFault(f"UR {c.host}: moveJ refused by the controller")
                while True:
                    time.sleep(c.controller_period_s)
                    self._check_alive()
                    if self._protective_stopped():
                        raise ProtectiveStop(f"UR {c.host}: protective stop during moveJ")
                    if self._stopped_since(generation):
                        self._stop_j()
                        break
                    if self._settled_on(target)[0]:
                        break
                    if time.monotonic() > deadline:
                        self._stop_j()
                        raise DeviceTimeout(f"UR {c.host}: moveJ did not arrive in {budget:.3g} s")
        finally:
            self._executing = False
            self._stopped_ok.set()
        return self.joint_state()

    def _stop_j(self) -> bool:
        if not (self._link_ok() and self._is_fresh() and self._ctrl.isProgramRunning()):
            return False
        try:
            self._ctrl.stopJ(self.config.stop_accel_rad_s2, False)
            return True
        except RuntimeError as err:
            log.warning("UR %s: stopJ failed: %s", self.config.host, err)
            return False

    def stop(self) -> bool:
        """Ask a running stream or move to stop, or stopJ an idle arm; never raises."""
        try:
            if self._ctrl is None or self._lost or not self._link_ok():
                return False
            if self._owns_stop_counter:
                self._bump_stop()
            if self._executing:
                # The streaming thread owns the library objects; it stops and reports back
                # (execute() clears the event when it starts and sets it when it ends).
                if not self._stopped_ok.wait(self.config.timeout_s + 0.5):
                    return False
            else:
                with self._io_lock:
                    if self._ctrl.isProgramRunning() and self._is_fresh():
                        self._stop_j()
            return self.is_connected and self._at_rest()
        except Exception as err:  # stop() is called from error handlers: never raise
            log.warning("UR %s: stop failed: %s", self.config.host, err)
            return False

    def _at_rest(self) -> bool:
        qd = np.asarray(self._recv.getActualQd(), dtype=np.float64)
        return bool(np.abs(qd).max() <= self.config.settle_speed_tolerance_rad_s)

    def clear_fault(self) -> None:
        """Unlock a protective stop through the dashboard and restart the control script."""
        self._check_link()
        c = self.config
        dash = self._dash
        if dash is None:  # set together with the ur_rtde objects that _check_link found
            raise NotConnected(f"UR {c.host}: not connected (call connect() first)")
        deadline = time.monotonic() + c.clear_fault_timeout_s
        if self._protective_stopped():
            dash.command("close safety popup")
            while True:
                reply = dash.command("unlock protective stop")
                if reply.lower().startswith("protective stop releasing"):
                    break
                if time.monotonic() > deadline:
                    raise DeviceTimeout(
                        f"UR {c.host}: protective stop not unlocked within "
                        f"{c.clear_fault_timeout_s} s (last answer {reply!r})"
                    )
                # A controller refuses to unlock for 5 s after the stop; ask again.
                time.sleep(0.2)
            while self._protective_stopped():
                if time.monotonic() > deadline:
                    raise DeviceTimeout(f"UR {c.host}: safety mode stayed PROTECTIVE_STOP")
                time.sleep(c.controller_period_s)
            log.info("UR %s: protective stop unlocked", c.host)
        fault = self._blocking_fault()
        if fault:
            raise DeviceFault(f"UR {c.host}: still in {fault} after recovery")
        with self._io_lock:
            if not self._ctrl.isProgramRunning():
                self._check_alive()
                self._ctrl.reuploadScript()
                start_deadline = time.monotonic() + c.program_start_timeout_s
                while not self._ctrl.isProgramRunning():
                    if time.monotonic() > start_deadline:
                        raise DeviceTimeout(
                            f"UR {c.host}: the control script did not start within "
                            f"{c.program_start_timeout_s} s"
                        )
                    time.sleep(c.controller_period_s)

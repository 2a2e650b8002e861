"""One abstract interface per device role: arm, mobile base, tying tool, RGB-D camera.

Rules every implementation follows (the contract suites in `tests/drivers/` check them):

- `connect()` / `close()` and context-manager use; `close()` is idempotent and never raises
  for a broken link; a command before `connect()` raises `NotConnected`.
- Every blocking call is bounded by a timeout (a config default, overridable per call); a
  device that does not answer raises `DeviceTimeout`, a broken link `ConnectionLost`.
- Commands return what was actually sent or executed, not what was asked for.
- Safety limits are config fields, enforced in the driver itself (not only in the planner),
  and logged when they clamp. Non-finite commands are always refused with `LimitExceeded`.
- `stop()` never raises: it is called from error handlers, so it makes a bounded attempt and
  returns whether the device confirmed the stop.
- A stop is never lost in the window between a caller's last safety check and the command.
  Every `stop()` bumps the device's `stop_generation`; a caller reads it *before* its own
  last check (e-stop flag, cancel) and passes it to `execute()` / `move_to()` / `tie()` /
  `command_velocity()`. The driver compares it with its own counter atomically at the point
  of command and sends nothing when a stop came in between (a trajectory ends `stopped`
  with no sample sent, a tie `ABORTED` before the trigger, a velocity command goes out as
  zero). Without the argument the call takes the generation at its own entry.

Over 500 lines on purpose: the four role interfaces and their shared value types are the
contract every driver and twin is checked against, read as one page.
"""

from __future__ import annotations

import enum
import logging
import math
import threading
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import ClassVar, Self

import numpy as np
import numpy.typing as npt

from drivers.errors import LimitExceeded
from motion.types import JointTrajectory
from perception.frames import CameraIntrinsics, RGBDFrame
from rebar_common.se3 import planar_T

FloatArray = npt.NDArray[np.float64]


class Device(ABC):
    """Lifecycle shared by every device driver."""

    #: Device role in the registry and config: "arm", "base", "tool" or "camera".
    role: ClassVar[str] = ""

    @abstractmethod
    def connect(self) -> None:
        """Open the link and check the device answers; bounded by the config timeout."""

    @abstractmethod
    def close(self) -> None:
        """Release the link; idempotent and never raises."""

    @property
    @abstractmethod
    def is_connected(self) -> bool: ...

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class StopCounter:
    """The stop generation of one device: bumped by every `stop()`, read by its callers.

    `claim(generation)` is the atomic point-of-command check: under the counter's lock it
    says whether no stop came since `generation`, and while the caller holds `lock` (the
    `with counter.lock:` block around check and send) no `bump()` can slip in between.
    """

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self._value = 0

    @property
    def value(self) -> int:
        with self.lock:
            return self._value

    def bump(self) -> int:
        with self.lock:
            self._value += 1
            return self._value

    def resolve(self, generation: int | None) -> int:
        """The generation a command runs under: the caller's, or now's when it gave none."""
        return self.value if generation is None else int(generation)

    def stopped_since(self, generation: int) -> bool:
        with self.lock:
            return self._value != generation


# --------------------------------------------------------------------------------------------
# Limits shared by the implementations
# --------------------------------------------------------------------------------------------


def require_finite(name: str, value: float) -> float:
    """Refuse NaN/inf commands: clamping them would silently invent a command."""
    if not isinstance(value, (int, float, np.floating, np.integer)) or not math.isfinite(value):
        raise LimitExceeded(f"{name}={value!r}: expected a finite number")
    return float(value)


def clamp_symmetric(
    name: str, value: float, limit: float, strict: bool, logger: logging.Logger
) -> tuple[float, bool]:
    """Clamp `value` to [-limit, limit]; log when it clamps, or raise when `strict`."""
    value = require_finite(name, value)
    if abs(value) <= limit:
        return value, False
    if strict:
        raise LimitExceeded(f"{name}={value:.4g} exceeds the limit ±{limit:.4g}")
    clamped = math.copysign(limit, value)
    logger.warning("%s=%.4g exceeds the limit ±%.4g: clamped to %.4g", name, value, limit, clamped)
    return clamped, True


# --------------------------------------------------------------------------------------------
# Arm
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ArmLimits:
    """Joint-space safety limits checked on every streamed trajectory before it moves."""

    # Defaults: the UR10e datasheet (elbow +-pi, 120 deg/s base and shoulder, 180 deg/s rest).
    q_min_rad: tuple[float, ...] = (
        -2 * math.pi,
        -2 * math.pi,
        -math.pi,
        -2 * math.pi,
        -2 * math.pi,
        -2 * math.pi,
    )
    q_max_rad: tuple[float, ...] = (
        2 * math.pi,
        2 * math.pi,
        math.pi,
        2 * math.pi,
        2 * math.pi,
        2 * math.pi,
    )
    qd_max_rad_s: tuple[float, ...] = (
        2 * math.pi / 3,
        2 * math.pi / 3,
        math.pi,
        math.pi,
        math.pi,
        math.pi,
    )
    #: The first sample must be this close to the measured joints, or the arm would jump.
    start_tolerance_rad: float = 0.05


@dataclass(frozen=True)
class JointState:
    """Measured joint positions and velocities, `(n_joints,)` each, at `stamp_s`."""

    q_rad: FloatArray
    qd_rad_s: FloatArray
    stamp_s: float


@dataclass(frozen=True)
class ArmStatus:
    connected: bool
    protective_stop: bool
    executing: bool
    message: str = ""


@dataclass(frozen=True)
class ExecutionResult:
    """What the driver actually streamed, and what the arm reported at each sample.

    q_sent_rad and q_measured_rad are `(n_sent, n_joints)`; stamps_s is `(n_sent,)`.
    """

    label: str
    period_s: float
    n_planned: int
    q_sent_rad: FloatArray
    q_measured_rad: FloatArray
    stamps_s: FloatArray
    completed: bool
    reason: str = ""

    @property
    def n_sent(self) -> int:
        return int(self.q_sent_rad.shape[0])

    @staticmethod
    def from_samples(
        trajectory: JointTrajectory,
        period_s: float,
        sent: Sequence[FloatArray],
        measured: Sequence[FloatArray],
        stamps_s: Sequence[float],
        completed: bool,
        reason: str,
    ) -> ExecutionResult:
        """The result of streaming `trajectory` from the per-sample lists a driver kept
        (empty lists give `(0, n_joints)` arrays)."""
        shape = (0, trajectory.n_joints)
        return ExecutionResult(
            label=trajectory.label,
            period_s=period_s,
            n_planned=trajectory.n_samples,
            q_sent_rad=np.array(sent) if len(sent) else np.zeros(shape),
            q_measured_rad=np.array(measured) if len(measured) else np.zeros(shape),
            stamps_s=np.array(stamps_s, dtype=np.float64),
            completed=completed,
            reason=reason,
        )


def check_trajectory(trajectory: JointTrajectory, limits: ArmLimits, q_now_rad: FloatArray) -> None:
    """Refuse a trajectory that leaves the joint limits or starts away from the arm.

    A trajectory is refused whole rather than clamped: clamping samples would change the
    path in Cartesian space and could drive the tool into the cage.
    """
    n = trajectory.n_joints
    if n != len(limits.q_min_rad) or n != q_now_rad.shape[0]:
        raise LimitExceeded(
            f"trajectory {trajectory.label!r} has {n} joints: the arm has {q_now_rad.shape[0]}"
        )
    q_min = np.asarray(limits.q_min_rad)
    q_max = np.asarray(limits.q_max_rad)
    qd_max = np.asarray(limits.qd_max_rad_s)
    q, qd = trajectory.q_rad, trajectory.qd_rad_s
    below = q < q_min
    above = q > q_max
    if below.any() or above.any():
        k, j = np.argwhere(below | above)[0]
        raise LimitExceeded(
            f"trajectory {trajectory.label!r} sample {k} joint {j} q={q[k, j]:.4f} rad lies "
            f"outside [{q_min[j]:.4f}, {q_max[j]:.4f}]"
        )
    fast = np.abs(qd) > qd_max
    if fast.any():
        k, j = np.argwhere(fast)[0]
        raise LimitExceeded(
            f"trajectory {trajectory.label!r} sample {k} joint {j} qd={qd[k, j]:.4f} rad/s "
            f"exceeds ±{qd_max[j]:.4f}"
        )
    # Sampled velocities can be consistent while positions jump; check the finite difference.
    if trajectory.n_samples > 1:
        step = np.abs(np.diff(q, axis=0)) / trajectory.period_s
        jump = step > qd_max * 1.5 + 1e-9
        if jump.any():
            k, j = np.argwhere(jump)[0]
            raise LimitExceeded(
                f"trajectory {trajectory.label!r} jumps at sample {k + 1} joint {j}: "
                f"{step[k, j]:.4f} rad/s between samples exceeds ±{qd_max[j]:.4f}"
            )
    offset = np.abs(q[0] - q_now_rad)
    if (offset > limits.start_tolerance_rad).any():
        j = int(np.argmax(offset))
        raise LimitExceeded(
            f"trajectory {trajectory.label!r} starts {offset[j]:.4f} rad away from the arm on "
            f"joint {j} (tolerance {limits.start_tolerance_rad} rad)"
        )


class ArmDriver(Device):
    role: ClassVar[str] = "arm"

    @property
    @abstractmethod
    def n_joints(self) -> int: ...

    @abstractmethod
    def joint_state(self, timeout_s: float | None = None) -> JointState:
        """The newest measured joint state."""

    @property
    @abstractmethod
    def stop_generation(self) -> int:
        """How many `stop()` calls so far; pass it to `execute()` (see the module rules)."""

    @abstractmethod
    def execute(
        self,
        trajectory: JointTrajectory,
        timeout_s: float | None = None,
        *,
        stop_generation: int | None = None,
    ) -> ExecutionResult:
        """Stream `trajectory` sample by sample at its period; block until done.

        A `stop()` after `stop_generation` (read by the caller before its last check) ends
        the call with `reason="stopped"`, before the first sample when it came first.

        Raises `LimitExceeded` before moving for a trajectory outside the limits, and
        `ProtectiveStop` / `ConnectionLost` / `DeviceTimeout` with `.executed` holding the
        `ExecutionResult` of the part that ran.
        """

    @abstractmethod
    def stop(self) -> bool:
        """Decelerate to standstill; never raises; True when the arm confirmed."""

    @abstractmethod
    def status(self) -> ArmStatus: ...

    @abstractmethod
    def clear_fault(self) -> None:
        """Clear a protective stop once its cause is gone."""


# --------------------------------------------------------------------------------------------
# Mobile base
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BaseLimits:
    v_max_mps: float = 0.5
    omega_max_rad_s: float = 1.0
    accel_max_mps2: float = 0.5
    alpha_max_rad_s2: float = 1.5
    #: Raise `LimitExceeded` instead of clamping a command outside the limits.
    strict: bool = False


@dataclass(frozen=True)
class VelocityCommand:
    """The twist that was actually sent (after clamping), and what had been requested."""

    v_mps: float
    omega_rad_s: float
    requested_v_mps: float
    requested_omega_rad_s: float
    clamped: bool
    stamp_s: float


@dataclass(frozen=True)
class Odometry:
    """Planar pose of the base in its odometry frame, and its measured twist."""

    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float
    omega_rad_s: float
    stamp_s: float

    @property
    def odom_T_base(self) -> FloatArray:
        return planar_T(self.x_m, self.y_m, self.yaw_rad)


@dataclass(frozen=True)
class BaseStatus:
    connected: bool
    #: The base stopped by itself because velocity commands stopped arriving.
    watchdog_tripped: bool
    estop: bool
    faults: tuple[str, ...] = ()
    v_mps: float = 0.0
    omega_rad_s: float = 0.0


class BaseDriver(Device):
    role: ClassVar[str] = "base"

    @property
    @abstractmethod
    def limits(self) -> BaseLimits: ...

    @property
    @abstractmethod
    def watchdog_timeout_s(self) -> float:
        """The base stops by itself when no velocity command arrives for this long."""

    @property
    @abstractmethod
    def stop_generation(self) -> int:
        """How many `stop()` calls so far; pass it to `command_velocity()`."""

    @abstractmethod
    def command_velocity(
        self, v_mps: float, omega_rad_s: float, *, stop_generation: int | None = None
    ) -> VelocityCommand:
        """Send one twist command; it holds only until the watchdog expires.

        After a `stop()` since `stop_generation` the base is sent zero instead, and the
        returned command says so (`clamped`, zero twist).
        """

    @abstractmethod
    def odometry(self, timeout_s: float | None = None) -> Odometry: ...

    @abstractmethod
    def stop(self) -> bool:
        """Command zero velocity; never raises; True when the base confirmed."""

    @abstractmethod
    def status(self, timeout_s: float | None = None) -> BaseStatus: ...

    @abstractmethod
    def clear_faults(self) -> None: ...


# --------------------------------------------------------------------------------------------
# Tying tool
# --------------------------------------------------------------------------------------------


class TieStatus(enum.StrEnum):
    OK = "ok"
    JAM = "jam"
    NO_WIRE = "no_wire"
    #: The tool accepted the trigger but did not report completion within the timeout.
    TIMEOUT = "timeout"
    FAULT = "fault"
    #: The cycle was interrupted by `TyingTool.stop()` (an e-stop); the tool is idle again
    #: and the crossing may be half tied.
    ABORTED = "aborted"


@dataclass(frozen=True)
class TieResult:
    status: TieStatus
    cycle_time_s: float
    message: str = ""

    @property
    def ok(self) -> bool:
        return self.status is TieStatus.OK


@dataclass(frozen=True)
class ToolStatus:
    connected: bool
    ready: bool
    busy: bool
    wire_ok: bool
    #: Fault name ("jam", "no_wire", "overcurrent", ...) or None.
    fault: str | None = None
    ties_done: int = 0


#: A tying tool's cycle when its config does not say (s).
DEFAULT_TIE_CYCLE_S = 1.2


class TyingTool(Device):
    role: ClassVar[str] = "tool"

    @property
    def nominal_cycle_s(self) -> float:
        """How long one tie cycle takes (s), from the tool's config: what a tying plan
        allows for the tie and overlaps its planning with."""
        return DEFAULT_TIE_CYCLE_S

    @property
    @abstractmethod
    def stop_generation(self) -> int:
        """How many `stop()` calls so far; pass it to `tie()` (see the module rules)."""

    @abstractmethod
    def tie(
        self, timeout_s: float | None = None, *, stop_generation: int | None = None
    ) -> TieResult:
        """Trigger one tie and wait for its outcome.

        After a `stop()` since `stop_generation` the tool is not triggered: the result is
        `ABORTED` with no cycle run.

        Jams, missing wire and a cycle that does not finish in time are results (the tool
        answered); a link that does not answer raises `DeviceTimeout` / `ConnectionLost`.
        A cycle interrupted by `stop()` ends with `TieStatus.ABORTED`.
        """

    @abstractmethod
    def stop(self) -> bool:
        """Abort a running tie cycle; never raises; True when the tool confirmed.

        Safe to call from another thread while `tie()` blocks: that `tie()` then returns
        `TieStatus.ABORTED` promptly, and the tool is left idle (not mid-cycle, not
        faulted), so the next `tie()` works. Idle, it is a confirmed no-op. Bounded by the
        driver's reply timeout (and retries); a tool that does not answer gives False.
        """

    @abstractmethod
    def status(self, timeout_s: float | None = None) -> ToolStatus: ...

    @abstractmethod
    def clear_fault(self) -> None: ...


# --------------------------------------------------------------------------------------------
# RGB-D camera
# --------------------------------------------------------------------------------------------


@dataclass
class CameraStats:
    """Frame accounting; `late` counts frames older than the configured latency on arrival."""

    received: int = 0
    dropped: int = 0
    late: int = 0
    decode_errors: int = 0
    stale_reads: int = 0
    extra: dict[str, float] = field(default_factory=dict)


class RGBDCamera(Device):
    role: ClassVar[str] = "camera"

    @property
    @abstractmethod
    def intrinsics(self) -> CameraIntrinsics: ...

    @abstractmethod
    def read(self, max_age_s: float, timeout_s: float | None = None) -> RGBDFrame:
        """The newest frame, at most `max_age_s` old.

        Waits up to `timeout_s` for a fresh enough frame; raises `StaleFrame` when only an
        older one is there and `NoFrame` when none arrived at all.
        """

    @abstractmethod
    def stats(self) -> CameraStats: ...

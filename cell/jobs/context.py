"""What every step of a job works with: the cell, the journal, the job's state machine,
and the robot moves the steps share (arm to a joint pose, tool retract, one servoed base
leg, perceiving from the survey pose) with their clearance checks.

`RobotState` is what the runner remembers about the robot from one job to the next (the
tool may be among the bars; the collision checker); `JobContext` lives for one job.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from cell.assembly import Cell
from cell.jobs.records import SimState
from cell.jobs.states import AbortFlags, JobMachine, checkpoint
from cell.journal import Journal
from cell.schemas import JobRecord
from drivers.interfaces import Odometry
from motion.base_servo import LegServo, Pose2D
from motion.base_sweep import BaseLeg, Footprint, cage_after, check_base_sweep, robot_parts
from motion.collision import CagePlane, CollisionChecker, sample_indices
from motion.trajectory import cartesian_line, joint_motion
from perception.frames import RGBDFrame
from perception.pipeline import PerceptionParams, PerceptionResult
from rebar_common.errors import JobError, MotionError

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]

#: How far the tool backs out along its axis before a recovery move (the approach
#: stand-off of the tying plan).
RETRACT_M = 0.10
#: The bars' front surface lies this far in front of the crossing centres (a bar radius
#: and some), toward the robot.
CAGE_FRONT_M = 0.02
CONTROL_PERIOD_S = 0.02
FRAME_MAX_AGE_S = 0.2
#: The arm settles this long in the survey pose before the exposure (s, cell clock).
SETTLE_S = 0.05

Emit = Callable[..., None]


@dataclass(frozen=True)
class Survey:
    """Where a job perceives from: its survey joints and the inclination (rad, top
    leaning away) of the layer they face (`cell.jobs.dock`)."""

    q_rad: F64
    tilt_rad: float = 0.0


@dataclass
class RobotState:
    """What the runner knows about the robot across jobs."""

    #: The tool may be among the bars: set when an approach starts, cleared when its
    #: retract completes. Start-up assumes the worst (a restart may find the arm
    #: anywhere), so the first move to the survey pose backs the tool out first.
    tool_in_cage: bool = True
    #: The cage's front surface in the base frame as last perceived (None until a
    #: perception has seen it; the base moves keep it in step), for the clearance checks
    #: of arm and base moves. Every job starts without one (the base may have been moved).
    cage_front: CagePlane | None = None
    #: This job's survey pose where the layer is inclined (`cell.jobs.dock`: the tool
    #: tilted to face it); None: the cell's level one. Every job starts without one.
    survey: Survey | None = None
    checker: CollisionChecker | None = field(default=None, repr=False)


@dataclass
class Perceived:
    """One frame from the survey pose and what perception made of it."""

    frame: RGBDFrame
    result: PerceptionResult
    q_rad: F64
    base_T_cam: F64


@dataclass
class JobContext:
    cell: Cell
    journal: Journal
    machine: JobMachine
    flags: AbortFlags
    robot: RobotState
    #: Saves the record (journal), under the runner's lock.
    save_record: Callable[[JobRecord], None]
    #: Publishes an event of the record: `emit(rec, kind, **extra)`.
    emit_event: Emit
    #: This job's perception parameters (the shared front end's are never changed).
    params: PerceptionParams
    on_base_motion: Callable[[float], None] | None = None
    on_zone: Callable[[str, Any], None] | None = None
    #: Odometry resets the base servo saw in this job (`odometry_jump`).
    odometry_resets: int = 0
    #: A site zone job (`cell.jobs.site_zone`): called with (journal order, position in the
    #: cage frame) before every tie, after the last abort check; raises to stop the zone.
    tie_gate: Callable[[int, F64], None] | None = None
    #: ... and with (journal order, position, result) after every tie was journalled.
    tie_done: Callable[[int, F64, str], None] | None = None
    #: The last capture `perceive` made (the docking's last one sizes a cage job's zones).
    last_seen: Perceived | None = None

    @property
    def rec(self) -> JobRecord:
        return self.machine.rec

    @property
    def job_id(self) -> str:
        return self.machine.rec.job_id

    def check(self) -> None:
        """The abort checkpoint (e-stop, cancel)."""
        checkpoint(self.flags, self.job_id)

    def save(self) -> None:
        self.save_record(self.rec)

    def emit(self, kind: str, **extra: Any) -> None:
        self.emit_event(self.rec, kind, **extra)

    def save_sim_state(self) -> None:
        save_sim_state(self.cell, self.journal)

    # -- arm -----------------------------------------------------------------------------

    def execute(self, traj: Any) -> None:
        # The generation is read before the last check: a stop after it, however late,
        # reaches the driver's own point-of-command check (drivers/interfaces.py rules).
        generation = self.cell.arm.stop_generation
        self.check()
        res = self.cell.arm.execute(traj, stop_generation=generation)
        if not res.completed:
            self.check()
            raise JobError(f"trajectory {traj.label!r} did not complete: {res.reason}")

    def move_arm_to(self, q_target: F64, label: str) -> None:
        q_now = self.cell.arm.joint_state().q_rad
        if float(np.max(np.abs(q_now - q_target))) < 1e-4:
            self.robot.tool_in_cage = False
            return
        if self.robot.tool_in_cage:
            self.retract_tool()
            q_now = self.cell.arm.joint_state().q_rad
        lim = self.cell.robot.limits.scaled(0.5, 0.5, 0.5)
        traj = joint_motion(
            q_now, q_target, lim, joint_names=self.cell.robot.joint_names, label=label
        )
        self.check_arm_path(traj.q_rad, label)
        self.execute(traj)

    def check_arm_path(self, q_rad: F64, label: str) -> None:
        """Refuse a joint move that would sweep an arm link into the cage as last seen.

        The start state is not checked: a move that begins too close is the way out."""
        if self.robot.cage_front is None:
            return
        checker = self.collision_checker()
        checker.set_cage(self.robot.cage_front)
        for i in sample_indices(q_rad, 0.02)[1:]:
            hit = checker.first_collision(q_rad[i])
            if hit is not None:
                raise JobError(
                    f"joint move {label!r} would bring {hit[0]} into {hit[1]} "
                    f"(sample {int(i)} of {q_rad.shape[0]})"
                )

    def collision_checker(self) -> CollisionChecker:
        """The cell's one collision checker (building it loads the robot's geometry)."""
        if self.robot.checker is None:
            self.robot.checker = CollisionChecker(
                self.cell.robot, cage_margin_m=self.cell.config.robot.arm_clearance_m
            )
        return self.robot.checker

    def retract_tool(self) -> None:
        """Back the tool out along its own axis before a joint-space move.

        After an e-stop, a cancel or a fault the tool may still straddle a crossing; a
        joint move from there would drag it through the bars. If the straight retract is
        not reachable (the tool was already clear, near a joint limit), the joint move
        goes ahead and the reason is logged.
        """
        cell = self.cell
        q_now = np.asarray(cell.arm.joint_state().q_rad, dtype=np.float64)
        base_T_tcp = cell.robot.base_T_tcp(q_now)
        back = np.eye(4)
        back[2, 3] = -RETRACT_M  # tool z points into the cage
        try:
            line = cartesian_line(
                cell.ik,
                base_T_tcp,
                base_T_tcp @ back,
                q_now,
                cell.robot.limits.scaled(0.5, 0.5, 0.5),
                label="recover-retract",
            )
        except MotionError as err:
            log.warning(
                "job %s: no straight retract from the current pose (%s): moving in joint space",
                self.job_id,
                err,
            )
            self.robot.tool_in_cage = False
            return
        self.execute(line.trajectory)
        self.robot.tool_in_cage = False

    # -- base ----------------------------------------------------------------------------

    def check_base_move(
        self,
        legs: list[BaseLeg],
        cage: CagePlane | None,
        start_xy_yaw: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        """Refuse a base move that would bring the arm, the tool or the chassis nearer the
        cage than `robot.base_clearance_m`, before anything moves."""
        if cage is None:
            log.warning(
                "job %s: no cage surface known: base move not clearance-checked", self.job_id
            )
            return
        cfg = self.cell.config.robot
        q = np.asarray(self.cell.arm.joint_state().q_rad, dtype=np.float64)
        parts = robot_parts(
            self.cell.robot,
            q,
            tool_radius_m=cfg.tool_radius_m,
            footprint=Footprint(**cfg.footprint.model_dump()),
        )
        res = check_base_sweep(parts, cage, legs, cfg.base_clearance_m, start_xy_yaw=start_xy_yaw)
        log.info(
            "job %s: base move clear of the cage by %.3f m at least (%s, leg %d)",
            self.job_id,
            res.min_clearance_m,
            res.part,
            res.leg,
        )

    def carry_cage(self, legs: list[BaseLeg]) -> None:
        """Carry the known cage surface into the base frame the legs end in."""
        if self.robot.cage_front is not None:
            self.robot.cage_front = cage_after(self.robot.cage_front, legs)

    def servo(
        self, target: float, angular: bool, progress: Callable[[float], None] | None = None
    ) -> None:
        """Turn (angular) or drive straight by `target` on odometry (`motion.base_servo`);
        `progress(done)` is called every control period (the move is journalled with it)."""
        base, cell = self.cell.base, self.cell
        lim = base.limits

        def leg_from(amount: float, odo: Odometry) -> LegServo:
            return LegServo.for_leg(
                amount,
                angular,
                Pose2D(odo.x_m, odo.y_m, odo.yaw_rad),
                v_max_mps=lim.v_max_mps,
                omega_max_rad_s=lim.omega_max_rad_s,
                accel_max_mps2=lim.accel_max_mps2,
                alpha_max_rad_s2=lim.alpha_max_rad_s2,
            )

        odo0 = base.odometry()
        leg = leg_from(target, odo0)
        # Progress made before an odometry reset (a rebooted base controller starts its
        # odometry at 0 again): the leg goes on from the new origin for the rest.
        before_reset, last_done, prev = 0.0, 0.0, odo0
        t_end = cell.now_s() + leg.budget_s
        try:
            while True:
                generation = base.stop_generation
                self.check()
                odo = base.odometry()
                jump = odometry_jump(prev, odo, lim.v_max_mps, lim.omega_max_rad_s)
                if jump is not None:
                    before_reset += last_done
                    log.warning(
                        "job %s: base odometry jumped (%s): reset? the %s goes on for the "
                        "remaining %.4f from the new origin",
                        self.job_id,
                        jump,
                        "turn" if angular else "drive",
                        target - before_reset,
                    )
                    leg = leg_from(target - before_reset, odo)
                    self.odometry_resets += 1
                prev = odo
                step = leg.step(
                    Pose2D(odo.x_m, odo.y_m, odo.yaw_rad),
                    odo.omega_rad_s if angular else odo.v_mps,
                )
                last_done = step.done
                if progress is not None:
                    progress(before_reset + step.done)
                if self.on_base_motion is not None:
                    self.on_base_motion(cell.now_s())
                if step.settled:
                    break
                if cell.now_s() > t_end:
                    raise JobError(
                        f"base {'turn' if angular else 'drive'} of {target:.4f} did not settle "
                        f"within {leg.budget_s:.1f} s (error {step.error:.4f})"
                    )
                base.command_velocity(*step.twist, stop_generation=generation)
                cell.sleep_s(CONTROL_PERIOD_S)
        finally:
            base.stop()

    # -- perception ----------------------------------------------------------------------

    @property
    def survey(self) -> Survey:
        """The survey pose of this job: tilted to an inclined layer, else the cell's."""
        return self.robot.survey if self.robot.survey is not None else Survey(self.cell.q_survey)

    @property
    def q_survey(self) -> F64:
        return self.survey.q_rad

    def perceive(self) -> Perceived:
        """The arm to the survey pose, settle, one frame through this job's perception."""
        cell = self.cell
        self.move_arm_to(self.q_survey, "survey")
        self.check()
        cell.sleep_s(SETTLE_S)  # let the arm settle before the exposure
        frame = cell.camera.read(max_age_s=FRAME_MAX_AGE_S)
        q = np.asarray(cell.arm.joint_state().q_rad, dtype=np.float64)
        result = cell.perception_for(self.params).run(frame)
        self.last_seen = Perceived(frame, result, q, cell.base_T_cam(q))
        return self.last_seen


#: An odometry step is a jump (a reset) beyond this many times what the base's speed
#: limits allow over the time between the two readings, plus a floor for noise.
JUMP_FACTOR = 3.0
JUMP_FLOOR_M = 0.01
JUMP_FLOOR_RAD = 0.02


def odometry_jump(
    prev: Odometry, now: Odometry, v_max_mps: float, omega_max_rad_s: float
) -> str | None:
    """Why `now` cannot follow `prev` by motion (a controller reboot or restarted driver
    resets the odometry to 0), or None."""
    dt = max(now.stamp_s - prev.stamp_s, CONTROL_PERIOD_S)
    moved = math.hypot(now.x_m - prev.x_m, now.y_m - prev.y_m)
    turned = abs(math.remainder(now.yaw_rad - prev.yaw_rad, 2 * math.pi))
    if now.stamp_s < prev.stamp_s:
        return f"stamp went back {prev.stamp_s - now.stamp_s:.3f} s"
    if moved > JUMP_FACTOR * v_max_mps * dt + JUMP_FLOOR_M:
        return f"{moved:.3f} m in {dt:.3f} s"
    if turned > JUMP_FACTOR * omega_max_rad_s * dt + JUMP_FLOOR_RAD:
        return f"{turned:.3f} rad in {dt:.3f} s"
    return None


def save_sim_state(cell: Cell, journal: Journal) -> None:
    """Journal the simulated robot's pose and joints (nothing without a sim world)."""
    w = cell.world
    if w is None:
        return
    T = w.world_T_base
    SimState(
        x_m=float(T[0, 3]),
        y_m=float(T[1, 3]),
        yaw_rad=math.atan2(float(T[1, 0]), float(T[0, 0])),
        q_rad=[float(v) for v in w.arm_state.q_rad],
    ).write(journal)

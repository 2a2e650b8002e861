"""The job runner: one job at a time through its state machine, the rest queued.

States: queued -> docking -> perceiving -> planning -> tying -> moving -> done | failed |
cancelled (DESIGN §5). A `dock` job is the closed docking loop; a `tie` job perceives the
zone in front of the robot, builds the poses, plans with `motion.plan.plan_tying`, streams
the segments to the arm and triggers the tool at each tie; a `cage` job docks and ties
`zones` zones, moving the base by the zone width between them.

Safety and faults:
- E-stop (`set_estop(True)`): arm, base and tool are stopped at once from the caller's
  thread (the sim arm stops at its next control sample, a tie in progress is aborted and
  ends `aborted`), the tool gets no further trigger, the
  running job fails with reason `estop`, queued jobs are cancelled (reason `estop`) and no
  job is accepted until the e-stop is released; then nothing moves until a new job comes.
- A driver fault (protective stop, lost link, tool jam or missing wire) fails the job with
  the fault as its reason and leaves the arm stopped where it is.
- Cancel: a queued job is cancelled at once; a running one stops its motion and ends
  `cancelled`.

Every transition and every intersection outcome is journalled before its event is
published (`cell.journal`); at start-up the job that was running is resumed.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
import traceback
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from cell.journal import Journal
from cell.schemas import (
    TERMINAL_STATES,
    BasePose,
    CageJobSpec,
    CellMode,
    CellState,
    DockingResult,
    DockSpec,
    IntersectionResult,
    JobEvent,
    JobRecord,
    JobState,
    Progress,
    TieSpec,
    parse_job_spec,
)
from cell.sim_cell import Cell
from drivers.interfaces import TieStatus, planar_T
from motion.base_sweep import BaseLeg, Footprint, check_base_sweep, end_pose, robot_parts
from motion.collision import CagePlane, CollisionChecker, sample_indices
from motion.plan import PlanOptions, TyingPlan, plan_tying
from motion.trajectory import cartesian_line, joint_motion
from perception.docking import estimate_docking
from perception.pipeline import PerceptionResult
from rebar_common.errors import CellError, DriverError, JobError, MotionError

log = logging.getLogger(__name__)

#: How far the tool backs out along its axis before a recovery move (the approach
#: stand-off of the tying plan).
RETRACT_M = 0.10
#: The bars' front surface lies this far in front of the crossing centres (a bar radius
#: and some), toward the robot.
CAGE_FRONT_M = 0.02
#: How far past its band's edge a zone looks for crossings the zone before it left out
#: (odometry slip on the shift between zones); well under half a bar spacing.
SEAM_MARGIN_M = 0.06
#: Crossings seen from two zones pair up within this distance after the odometry carry-over.
REGISTER_TOL_M = 0.07
F64 = npt.NDArray[np.float64]

#: Perceived intersections closer than this to a journalled one are the same intersection.
MATCH_TOL_M = 0.04
CONTROL_PERIOD_S = 0.02
FRAME_MAX_AGE_S = 0.2

Publisher = Callable[[str, dict[str, Any]], None]


class EstopEngaged(JobError):
    """A job was submitted while the e-stop is engaged."""

    code = "estop_engaged"


class _Abort(Exception):
    def __init__(self, state: JobState, reason: str) -> None:
        super().__init__(reason)
        self.state = state
        self.reason = reason


@dataclass
class ZoneOutcome:
    """What one zone's tie pass produced, kept for the demo's report."""

    zone: int
    perception: PerceptionResult | None
    plan: TyingPlan | None
    base_T_cam: F64 | None
    q_capture: F64 | None
    frame: Any = None


class JobRunner:
    def __init__(
        self,
        cell: Cell,
        journal: Journal,
        publish: Publisher | None = None,
        on_zone: Callable[[str, ZoneOutcome], None] | None = None,
    ) -> None:
        self.cell = cell
        self.journal = journal
        self._publish = publish or (lambda key, payload: None)
        self._on_zone = on_zone
        #: Called with the cell time every control period while the base moves (the
        #: report logs the base's path); must not raise.
        self.on_base_motion: Callable[[float], None] | None = None
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._jobs: dict[str, JobRecord] = {}
        self._queue: deque[str] = deque()
        self._seq: dict[str, int] = {}
        self._current: str | None = None
        self._cancel: set[str] = set()
        self._estop = threading.Event()
        self._faults: list[str] = []
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._resumed: set[str] = set()
        # The tool may be among the bars: set when an approach starts, cleared when its
        # retract completes. Start-up assumes the worst (a restart may find the arm
        # anywhere), so the first move to the survey pose backs the tool out first.
        self._tool_in_cage = True
        self._jord: dict[tuple[int, int], int] = {}
        # The cage's front surface in the base frame as last perceived (None until a
        # perception has seen it; the base moves keep it in step), for the clearance
        # checks of arm and base moves.
        self._cage_front: CagePlane | None = None
        self._checker: CollisionChecker | None = None
        self._load_journal()

    # -- start-up ------------------------------------------------------------------------

    def _load_journal(self) -> None:
        for raw in self.journal.jobs():
            try:
                rec = JobRecord.model_validate(raw)
            except Exception as err:  # a record from another version: report, keep going
                log.error("journal: unreadable job record %r: %s", raw.get("job_id"), err)
                continue
            self._jobs[rec.job_id] = rec
            if rec.state not in TERMINAL_STATES:
                self._queue.append(rec.job_id)
                if rec.state != JobState.QUEUED:
                    self._resumed.add(rec.job_id)
                    log.warning("journal: job %s was %s: resuming it", rec.job_id, rec.state)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="job-runner", daemon=True)
        self._thread.start()

    def shutdown(self, timeout_s: float = 5.0) -> None:
        with self._wake:
            self._stopping = True
            self._wake.notify_all()
        self.cell.arm.stop()
        self.cell.base.stop()
        if self._thread is not None:
            self._thread.join(timeout_s)

    # -- API -----------------------------------------------------------------------------

    def submit(self, spec_data: Any) -> JobRecord:
        spec = parse_job_spec(spec_data)
        with self._wake:
            if self._estop.is_set():
                raise EstopEngaged("the e-stop is engaged: release it before submitting a job")
            now = time.time()
            rec = JobRecord(
                job_id=uuid.uuid4().hex[:12],
                kind=spec.kind,
                spec=spec.model_dump(),
                state=JobState.QUEUED,
                created_s=now,
                updated_s=now,
            )
            self._jobs[rec.job_id] = rec
            self.journal.put_job(rec.model_dump(mode="json"))
            self._queue.append(rec.job_id)
            self._emit(rec, "state")
            self._wake.notify_all()
            return rec.model_copy(deep=True)

    def get(self, job_id: str) -> JobRecord:
        with self._lock:
            rec = self._jobs.get(job_id)
            if rec is None:
                raise JobError(f"no job {job_id!r}")
            return rec.model_copy(deep=True)

    def list(self) -> list[JobRecord]:
        with self._lock:
            return [r.model_copy(deep=True) for r in self._jobs.values()]

    def cancel(self, job_id: str) -> JobRecord:
        with self._wake:
            rec = self._jobs.get(job_id)
            if rec is None:
                raise JobError(f"no job {job_id!r}")
            if rec.state in TERMINAL_STATES:
                return rec.model_copy(deep=True)
            if job_id in self._queue and job_id != self._current:
                self._queue.remove(job_id)
                self._finish(rec, JobState.CANCELLED, "cancelled by request")
                return rec.model_copy(deep=True)
            self._cancel.add(job_id)
        self.cell.arm.stop()
        self.cell.base.stop()
        # The runner ends the job at its next check (within one control period).
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            with self._lock:
                if self._jobs[job_id].state in TERMINAL_STATES:
                    break
            time.sleep(0.01)
        return self.get(job_id)

    def set_estop(self, engage: bool) -> CellState:
        if engage:
            self._estop.set()
            # Stop first, bookkeeping after: these calls are bounded and never raise.
            self.cell.arm.stop()
            self.cell.base.stop()
            self.cell.tool.stop()
            with self._wake:
                for jid in list(self._queue):
                    if jid != self._current:
                        self._queue.remove(jid)
                        self._finish(self._jobs[jid], JobState.CANCELLED, "estop")
                self._wake.notify_all()
            log.error("e-stop engaged")
        else:
            with self._lock:
                busy = self._current is not None
            if busy:  # the running job is still winding down; release after it has ended
                deadline = time.monotonic() + 5.0
                while time.monotonic() < deadline:
                    with self._lock:
                        if self._current is None:
                            break
                    time.sleep(0.01)
            self._reset_faults()
            self._estop.clear()
            log.warning("e-stop released")
        return self.cell_state()

    def _reset_faults(self) -> None:
        """Releasing the e-stop is the operator's reset: clear what the drivers latched
        (protective stop, tool jam, base e-stop). A fault whose cause remains (no wire, a
        lost link) stays and is reported in the cell state."""
        cell = self.cell
        for name, clear in (
            ("arm", cell.arm.clear_fault),
            ("tool", cell.tool.clear_fault),
            ("base", cell.base.clear_faults),
        ):
            try:
                clear()
            except CellError as err:
                log.warning("reset: %s fault not cleared: %s", name, err)
        self._faults.clear()

    @property
    def estop_engaged(self) -> bool:
        return self._estop.is_set()

    def cell_state(self) -> CellState:
        cell = self.cell
        faults: list[str] = []
        q: list[float] = []
        pose = None
        try:
            q = [float(v) for v in cell.arm.joint_state().q_rad]
            if cell.arm.status().protective_stop:
                faults.append("arm: protective stop")
        except CellError as err:
            faults.append(f"arm: {err}")
        try:
            odo = cell.base.odometry()
            pose = BasePose(x_m=odo.x_m, y_m=odo.y_m, yaw_rad=odo.yaw_rad)
        except CellError as err:
            faults.append(f"base: {err}")
        try:
            ts = cell.tool.status()
            if ts.fault:
                faults.append(f"tool: {ts.fault}")
        except CellError as err:
            faults.append(f"tool: {err}")
        with self._lock:
            cur = self._jobs.get(self._current) if self._current else None
            queued = sum(1 for j in self._queue if j != self._current)
        if self._estop.is_set():
            mode = CellMode.ESTOP
        elif faults:
            mode = CellMode.FAULT
        elif cur is not None:
            mode = CellMode.BUSY
        else:
            mode = CellMode.IDLE
        return CellState(
            cell_id=cell.config.cell_id,
            mode=mode,
            estop=self._estop.is_set(),
            job_id=cur.job_id if cur else None,
            job_state=cur.state if cur else None,
            queued=queued,
            joint_positions_rad=q,
            base_pose=pose,
            faults=faults,
            stamp_s=time.time(),
        )

    def wait(self, job_id: str, timeout_s: float) -> JobRecord:
        """Block until the job ends (tests and the demo); bounded by `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            rec = self.get(job_id)
            if rec.state in TERMINAL_STATES:
                return rec
            time.sleep(0.02)
        raise JobError(f"job {job_id} did not end within {timeout_s} s")

    # -- bookkeeping ---------------------------------------------------------------------

    def _emit(self, rec: JobRecord, kind: str, **extra: Any) -> None:
        seq = self._seq.get(rec.job_id, 0) + 1
        self._seq[rec.job_id] = seq
        ev = JobEvent(
            job_id=rec.job_id,
            seq=seq,
            type=kind,  # type: ignore[arg-type]
            state=rec.state,
            reason=rec.reason,
            progress=rec.progress,
            stamp_s=time.time(),
            **extra,
        )
        try:
            self._publish(f"events/jobs/{rec.job_id}", ev.model_dump(mode="json"))
        except Exception as err:  # publishing must never take the runner down
            log.error("publishing an event of job %s failed: %s", rec.job_id, err)

    def _save(self, rec: JobRecord) -> None:
        rec.updated_s = time.time()
        self.journal.put_job(rec.model_dump(mode="json"))
        self._save_sim_state()

    def _save_sim_state(self) -> None:
        w = self.cell.world
        if w is None:
            return
        T = w.world_T_base
        self.journal.set_value(
            "sim_state",
            {
                "x_m": float(T[0, 3]),
                "y_m": float(T[1, 3]),
                "yaw_rad": math.atan2(float(T[1, 0]), float(T[0, 0])),
                "q_rad": [float(v) for v in w.arm_state.q_rad],
            },
        )

    def _set_state(self, rec: JobRecord, state: JobState) -> None:
        self._check(rec)
        with self._lock:
            if rec.state == state:
                return
            rec.state = state
            self._save(rec)
            self._emit(rec, "state")

    def _finish(self, rec: JobRecord, state: JobState, reason: str | None) -> None:
        with self._lock:
            rec.state = state
            rec.reason = reason
            self._save(rec)
            self._emit(rec, "state")
        log.info("job %s %s%s", rec.job_id, state, f": {reason}" if reason else "")

    def _check(self, rec: JobRecord) -> None:
        """Raise at once when the e-stop is engaged or the job is cancelled."""
        if self._estop.is_set():
            raise _Abort(JobState.FAILED, "estop")
        if rec.job_id in self._cancel:
            raise _Abort(JobState.CANCELLED, "cancelled by request")

    # -- the loop ------------------------------------------------------------------------

    def _loop(self) -> None:
        while True:
            with self._wake:
                while not self._stopping and not self._queue:
                    self._wake.wait(0.5)
                if self._stopping:
                    return
                job_id = self._queue[0]
                self._current = job_id
                rec = self._jobs[job_id]
            try:
                self._run(rec)
                self._finish(rec, JobState.DONE, None)
            except _Abort as ab:
                self._safe_stop()
                self._finish(rec, ab.state, ab.reason)
            except DriverError as err:
                self._safe_stop()
                self._faults.append(f"{err.code}: {err}")
                reason = "estop" if self._estop.is_set() else f"{err.code}: {err}"
                self._finish(rec, JobState.FAILED, reason)
            except CellError as err:
                self._safe_stop()
                reason = "estop" if self._estop.is_set() else f"{err.code}: {err}"
                self._finish(rec, JobState.FAILED, reason)
            except Exception as err:  # a bug must fail the job, not kill the runner
                self._safe_stop()
                log.error("job %s: internal error\n%s", job_id, traceback.format_exc())
                self._finish(rec, JobState.FAILED, f"internal_error: {type(err).__name__}: {err}")
            finally:
                with self._wake:
                    if self._queue and self._queue[0] == job_id:
                        self._queue.popleft()
                    self._cancel.discard(job_id)
                    self._current = None

    def _safe_stop(self) -> None:
        self.cell.arm.stop()
        self.cell.base.stop()
        self.cell.tool.stop()

    def _run(self, rec: JobRecord) -> None:
        spec = parse_job_spec(rec.spec)
        resumed = rec.job_id in self._resumed
        self._resumed.discard(rec.job_id)
        # The base may have been moved since the last job: the cage is perceived anew.
        self._cage_front = None
        if resumed:
            log.warning("job %s: resuming from zone %d", rec.job_id, rec.zone)
            self._restore_finished_zones(rec)
        if isinstance(spec, DockSpec):
            self._dock(rec, spec, 0)
        elif isinstance(spec, TieSpec):
            self._tie(rec, 0, spec.max_count, spec.order_method, band_m=None)
        else:
            self._cage(rec, spec)

    def _restore_finished_zones(self, rec: JobRecord) -> None:
        """Rebuild the results of the zones a resumed job had finished from the journal.

        The tie rows are written before every event, the job record only now and then, so
        after a kill the record may miss the last ties of a finished zone; the journal does
        not.
        """
        rows = [r for r in self.journal.ties(rec.job_id) if r.zone < rec.results.zones_done]
        if not rows:
            return
        finished = {r.zone for r in rows}
        with self._lock:
            rec.results.intersections = [
                r for r in rec.results.intersections if r.zone not in finished
            ] + [_result_from_row(r) for r in rows]
            self._recount(rec)
            self._save(rec)

    def _cage(self, rec: JobRecord, spec: CageJobSpec) -> None:
        sign = -1.0 if spec.direction == "right" else 1.0
        for zone in range(rec.zone, spec.zones):
            with self._lock:
                rec.zone = zone
                self._save(rec)
            if rec.results.zones_done <= zone:  # a resumed job may have tied it already
                self._dock(rec, spec, zone)
                self._tie(
                    rec,
                    zone,
                    spec.max_count,
                    spec.order_method,
                    band_m=spec.zone_width_m,
                    # The zone tied before lies on the side the base came from.
                    seam_side=0.0 if zone == 0 else -sign,
                )
                with self._lock:
                    rec.results.zones_done = zone + 1
                    self._save(rec)
            if zone + 1 < spec.zones:
                self._set_state(rec, JobState.MOVING)
                self._move_along(rec, zone, sign * spec.zone_width_m)
                with self._lock:
                    rec.zone = zone + 1
                    self._save(rec)
                self.journal.set_value(f"move/{rec.job_id}", None)

    # -- motion helpers ------------------------------------------------------------------

    def _execute(self, rec: JobRecord, traj: Any) -> None:
        self._check(rec)
        res = self.cell.arm.execute(traj)
        if not res.completed:
            self._check(rec)
            raise JobError(f"trajectory {traj.label!r} did not complete: {res.reason}")

    def _move_arm_to(self, rec: JobRecord, q_target: F64, label: str) -> None:
        q_now = self.cell.arm.joint_state().q_rad
        if float(np.max(np.abs(q_now - q_target))) < 1e-4:
            self._tool_in_cage = False
            return
        if self._tool_in_cage:
            self._retract_tool(rec)
            q_now = self.cell.arm.joint_state().q_rad
        lim = self.cell.robot.limits.scaled(0.5, 0.5, 0.5)
        traj = joint_motion(
            q_now, q_target, lim, joint_names=self.cell.robot.joint_names, label=label
        )
        self._check_arm_path(traj.q_rad, label)
        self._execute(rec, traj)

    def _check_arm_path(self, q_rad: F64, label: str) -> None:
        """Refuse a joint move that would sweep an arm link into the cage as last seen.

        The start state is not checked: a move that begins too close is the way out."""
        if self._cage_front is None:
            return
        checker = self._collision_checker()
        checker.set_cage(self._cage_front)
        for i in sample_indices(q_rad, 0.02)[1:]:
            hit = checker.first_collision(q_rad[i])
            if hit is not None:
                raise JobError(
                    f"joint move {label!r} would bring {hit[0]} into {hit[1]} "
                    f"(sample {int(i)} of {q_rad.shape[0]})"
                )

    def _collision_checker(self) -> CollisionChecker:
        """The cell's one collision checker (building it loads the robot's geometry)."""
        if self._checker is None:
            self._checker = CollisionChecker(self.cell.robot)
        return self._checker

    def _check_base_move(
        self,
        rec: JobRecord,
        legs: list[BaseLeg],
        cage: CagePlane | None,
        start_xy_yaw: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        """Refuse a base move that would bring the arm, the tool or the chassis nearer the
        cage than `robot.base_clearance_m`, before anything moves."""
        if cage is None:
            log.warning(
                "job %s: no cage surface known: base move not clearance-checked", rec.job_id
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
            rec.job_id,
            res.min_clearance_m,
            res.part,
            res.leg,
        )

    def _cage_after(self, legs: list[BaseLeg]) -> None:
        """Carry the known cage surface into the base frame the legs end in."""
        if self._cage_front is None or not legs:
            return
        x, y, yaw = end_pose(legs)
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        p = self._cage_front.point_m - np.array([x, y, 0.0])
        self._cage_front = CagePlane(R.T @ p, R.T @ self._cage_front.normal)

    def _retract_tool(self, rec: JobRecord) -> None:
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
                rec.job_id,
                err,
            )
            self._tool_in_cage = False
            return
        self._execute(rec, line.trajectory)
        self._tool_in_cage = False

    def _servo(
        self,
        rec: JobRecord,
        target: float,
        angular: bool,
        progress: Callable[[float], None] | None = None,
    ) -> None:
        """Turn (angular) or drive straight by `target` on odometry, P-control with limits;
        `progress(done)` is called every control period (the move is journalled with it)."""
        base, cell = self.cell.base, self.cell
        lim = base.limits
        odo0 = base.odometry()
        vmax = min(0.15, lim.v_max_mps) if not angular else min(0.4, lim.omega_max_radps)
        amax = 0.8 * (lim.alpha_max_radps2 if angular else lim.accel_max_mps2)
        budget_s = abs(target) / vmax + 3.0 * vmax / amax + 5.0
        t_end = cell.now_s() + budget_s
        tol = 2e-4  # rad or m
        try:
            while True:
                self._check(rec)
                odo = base.odometry()
                if angular:
                    done = math.remainder(odo.yaw_rad - odo0.yaw_rad, 2 * math.pi)
                    speed = odo.omega_radps
                else:
                    dx, dy = odo.x_m - odo0.x_m, odo.y_m - odo0.y_m
                    done = dx * math.cos(odo0.yaw_rad) + dy * math.sin(odo0.yaw_rad)
                    speed = odo.v_mps
                err = target - done
                if progress is not None:
                    progress(done)
                if self.on_base_motion is not None:
                    self.on_base_motion(cell.now_s())
                if abs(err) < tol and abs(speed) < 5e-3:
                    break
                if cell.now_s() > t_end:
                    raise JobError(
                        f"base {'turn' if angular else 'drive'} of {target:.4f} did not settle "
                        f"within {budget_s:.1f} s (error {err:.4f})"
                    )
                cmd = math.copysign(min(vmax, math.sqrt(2 * amax * abs(err)), 2.0 * abs(err)), err)
                if angular:
                    base.command_velocity(0.0, cmd)
                else:
                    base.command_velocity(cmd, 0.0)
                cell.sleep_s(CONTROL_PERIOD_S)
        finally:
            base.stop()

    def _move_along(self, rec: JobRecord, zone: int, lateral_m: float) -> None:
        """Shift the base sideways along the cage: turn, drive, turn back.

        The move is journalled as it goes (leg and progress within it), so a service that
        dies mid-move finishes the same move after a restart instead of starting it again,
        which would shift the next zone onto intersections already tied."""
        self._move_arm_to(rec, self.cell.q_survey, "survey")
        quarter = math.copysign(math.pi / 2, lateral_m)
        legs = [(quarter, True), (abs(lateral_m), False), (-quarter, True)]
        base_legs = [BaseLeg("turn" if ang else "drive", amt) for amt, ang in legs]
        key = f"move/{rec.job_id}"
        st = self.journal.get_value(key)
        if not (isinstance(st, dict) and st.get("zone") == zone):
            cage = self._cage_front
            # The cage surface in the move's start frame goes into the journal, so a move
            # finished after a restart is checked against the same surface.
            st = {
                "zone": zone,
                "leg": 0,
                "done": 0.0,
                "cage": None if cage is None else [cage.point_m.tolist(), cage.normal.tolist()],
            }
            self.journal.set_value(key, st)
        elif st["leg"] < len(legs):
            log.warning(
                "job %s: finishing the move after zone %d from leg %d (%.4f done)",
                rec.job_id,
                zone,
                st["leg"],
                st["done"],
            )
        cage_js = st.get("cage")
        cage_start = CagePlane(np.asarray(cage_js[0]), np.asarray(cage_js[1])) if cage_js else None
        first, done0 = int(st["leg"]), float(st["done"])
        if first < len(legs):
            # Where the base stands now, in the move's start frame.
            walked = [*base_legs[:first], BaseLeg(base_legs[first].kind, done0)]
            rest = [BaseLeg(base_legs[first].kind, base_legs[first].amount - done0)]
            self._check_base_move(
                rec, rest + base_legs[first + 1 :], cage_start, start_xy_yaw=end_pose(walked)
            )
        self._cage_front = cage_start
        for leg in range(int(st["leg"]), len(legs)):
            target, angular = legs[leg]
            already = float(st["done"]) if leg == st["leg"] else 0.0

            def note(done: float, leg: int = leg, already: float = already) -> None:
                self.journal.set_value(
                    key, {"zone": zone, "leg": leg, "done": already + done, "cage": cage_js}
                )
                self._save_sim_state()

            self._servo(rec, target - already, angular, progress=note)
            st = {"zone": zone, "leg": leg + 1, "done": 0.0, "cage": cage_js}
            self.journal.set_value(key, st)
        # The cage surface as it stands from the next zone's base pose (it is re-perceived
        # there; this is what the arm's move to the survey pose is checked against).
        self._cage_after(base_legs)
        self._save_sim_state()

    # -- perception ----------------------------------------------------------------------

    def _perceive(self, rec: JobRecord) -> tuple[Any, PerceptionResult, F64, F64]:
        self._move_arm_to(rec, self.cell.q_survey, "survey")
        self._check(rec)
        self.cell.sleep_s(0.05)  # let the arm settle before the exposure
        frame = self.cell.camera.read(max_age_s=FRAME_MAX_AGE_S)
        q = np.asarray(self.cell.arm.joint_state().q_rad, dtype=np.float64)
        result = self.cell.perception.run(frame)
        return frame, result, q, self.cell.base_T_cam(q)

    # -- dock ----------------------------------------------------------------------------

    def _dock(self, rec: JobRecord, spec: DockSpec | CageJobSpec, zone: int) -> None:
        self._set_state(rec, JobState.DOCKING)
        standoff = spec.standoff_m if spec.standoff_m is not None else self.cell.standoff_m
        last: DockingResult | None = None
        for it in range(1, spec.max_iterations + 1):
            frame, result, _q, b_T_c = self._perceive(rec)
            if not result.intersections or result.bar_diameter_m is None:
                raise JobError(
                    "docking: no intersections in view ("
                    + "; ".join(result.diagnostics or ["nothing detected"])
                    + ")"
                )
            est, _res, _kps = estimate_docking(
                frame,
                [i.detection for i in result.intersections],
                float(result.bar_diameter_m),
                b_T_c,
                rng=np.random.default_rng(it),
            )
            if not est.ok:
                raise JobError(f"docking: {est.reason}")
            d_err = est.distance_m - standoff
            ok = (
                abs(est.heading_err_rad) <= spec.heading_tol_rad
                and abs(d_err) <= spec.distance_tol_m
            )
            last = DockingResult(
                zone=zone,
                ok=ok,
                iterations=it,
                heading_err_rad=est.heading_err_rad,
                distance_err_m=d_err,
                lateral_offset_m=est.lateral_offset_m,
            )
            log.info(
                "dock zone %d it %d: heading %.3f deg, distance error %.1f mm",
                zone,
                it,
                math.degrees(est.heading_err_rad),
                d_err * 1e3,
            )
            if ok:
                break
            if result.plane is not None:
                n_b = b_T_c[:3, :3] @ np.asarray(result.plane.n, dtype=np.float64)
                p_b = b_T_c[:3, :3] @ (-result.plane.d * np.asarray(result.plane.n)) + b_T_c[:3, 3]
                self._cage_front = CagePlane(p_b + CAGE_FRONT_M * n_b, n_b)
            # After the turn the base faces the layer, so driving forward closes the gap.
            legs = [
                BaseLeg("turn", est.heading_err_rad),
                BaseLeg("drive", d_err * math.cos(est.heading_err_rad)),
            ]
            self._check_base_move(rec, legs, self._cage_front)
            self._servo(rec, legs[0].amount, angular=True)
            self._servo(rec, legs[1].amount, angular=False)
            self._cage_after(legs)
            self._save_sim_state()
        assert last is not None
        if not last.ok:
            last = last.model_copy(
                update={
                    "reason": (
                        f"did not converge in {spec.max_iterations} iterations: heading "
                        f"{math.degrees(last.heading_err_rad or 0):.3f} deg, distance error "
                        f"{(last.distance_err_m or 0) * 1e3:.1f} mm"
                    )
                }
            )
        with self._lock:
            rec.results.docking.append(last)
            self._save(rec)
            self._emit(rec, "docking", docking=last)
        if not last.ok:
            raise _Abort(JobState.FAILED, f"docking {last.reason}")

    # -- tie -----------------------------------------------------------------------------

    def _tie(
        self,
        rec: JobRecord,
        zone: int,
        max_count: int | None,
        order_method: str,
        band_m: float | None,
        seam_side: float = 0.0,
    ) -> None:
        cell = self.cell
        self._set_state(rec, JobState.PERCEIVING)
        cell.perception.params = dataclasses.replace(
            cell.perception.params, order_method=order_method
        )
        frame, result, q_cap, b_T_c = self._perceive(rec)
        items = [i for i in result.intersections if i.cam_T_obj is not None]
        if not items:
            raise JobError(
                "perception: no intersections with a pose ("
                + "; ".join(result.diagnostics or ["nothing detected"])
                + ")"
            )
        poses = [b_T_c @ i.cam_T_obj for i in items]  # type: ignore[operator]
        if band_m is not None:  # a cage zone: only the band in front of the base
            elsewhere = self._tied_in_other_zones(rec, zone, [T[:3, 3] for T in poses])
            keep, dropped = [], 0
            for k, T in enumerate(poses):
                if not self._in_zone(T[1, 3], band_m, seam_side):
                    continue
                if any(np.linalg.norm(T[:3, 3] - q) <= MATCH_TOL_M for q in elsewhere):
                    dropped += 1
                    continue
                keep.append(k)
            items = [items[k] for k in keep]
            poses = [poses[k] for k in keep]
            if dropped:
                log.info(
                    "job %s zone %d: %d crossings at the seam were tied in another zone",
                    rec.job_id,
                    zone,
                    dropped,
                )
                with self._lock:
                    rec.results.tied_in_other_zone += dropped
                    self._save(rec)
        # Resume: intersections already tied (or started: the tool may have fired) are
        # matched by position and never tied again.
        prior = self.journal.ties(rec.job_id, zone)
        done_idx: dict[int, Any] = {}
        for k, T in enumerate(poses):
            for row in prior:
                if np.linalg.norm(np.asarray(row.position_base_m) - T[:3, 3]) <= MATCH_TOL_M:
                    done_idx[k] = row
                    break
        todo = [k for k in range(len(poses)) if k not in done_idx]
        if max_count is not None:
            n_before = sum(1 for row in prior if row.status in ("ok", "started"))
            todo = todo[: max(0, max_count - max(n_before, len(done_idx)))]
        with self._lock:
            # This zone's results are rebuilt from the journal (a resumed job re-perceives).
            rec.results.intersections = [r for r in rec.results.intersections if r.zone != zone]
            for row in done_idx.values():
                rec.results.intersections.append(_result_from_row(row))
            self._recount(rec)
            self._save(rec)

        self._set_state(rec, JobState.PLANNING)
        n_b = b_T_c[:3, :3] @ np.asarray(result.plane.n) if result.plane is not None else None
        cage_plane = None
        if n_b is not None and poses:
            p0 = np.mean([T[:3, 3] for T in poses], axis=0)
            # The tool reaches into the front layer to tie, so the tying plan's cage starts
            # behind the crossings; the moves around it keep clear of the bars' front.
            cage_plane = CagePlane(p0 - 0.02 * n_b, n_b)
            self._cage_front = CagePlane(p0 + CAGE_FRONT_M * n_b, n_b)
        q_start = np.asarray(cell.arm.joint_state().q_rad, dtype=np.float64)
        t0 = time.perf_counter()
        plan = plan_tying(
            cell.robot,
            [poses[k] for k in todo],
            q_start,
            cage=cage_plane,
            options=PlanOptions(return_to_start=False),
            ik=cell.ik,
            # One checker for the plans and the survey moves (plan_tying places its cage).
            checker=self._collision_checker(),
            rng=np.random.default_rng(zone),
        )
        plan_s = time.perf_counter() - t0
        if self._on_zone is not None:
            self._on_zone(rec.job_id, ZoneOutcome(zone, result, plan, b_T_c, q_cap, frame))
        order_of = {j: items[k].order for j, k in enumerate(todo)}
        # Journal keys: the perception order, unless a journalled row (of an intersection
        # tied before a restart, at another position) holds it already; never overwrite one.
        used = {row.order for row in prior}
        free = 10000
        self._jord = {}
        for o in order_of.values():
            if o in used:
                while free in used:
                    free += 1
                self._jord[(zone, o)] = free
                used.add(free)
            else:
                used.add(o)
        pos_of = {j: poses[k][:3, 3] for j, k in enumerate(todo)}
        with self._lock:
            for s in plan.skipped:
                rec.results.intersections.append(
                    IntersectionResult(
                        zone=zone,
                        order=order_of[s.intersection],
                        position_base_m=[float(v) for v in pos_of[s.intersection]],
                        tie="skipped",
                        message=s.reason,
                    )
                )
            earlier = sum(
                1 for r in rec.results.intersections if r.zone < zone and r.tie != "skipped"
            )
            rec.progress = Progress(
                done=rec.progress.done, total=earlier + len(done_idx) + len(plan.tied)
            )
            self._save(rec)
            self._emit(rec, "state")
        log.info(
            "zone %d: %d intersections, %d already tied, %d planned, %d skipped (plan %.0f ms)",
            zone,
            len(poses),
            len(done_idx),
            len(plan.tied),
            len(plan.skipped),
            plan_s * 1e3,
        )

        self._set_state(rec, JobState.TYING)
        segs = list(plan.segments)
        times: dict[int, dict[str, float]] = {}
        for s in segs:
            i = s.intersection
            if i is None:
                self._execute(rec, s.trajectory)
                continue
            t = times.setdefault(i, {})
            if s.kind != "tie":
                if s.kind == "approach":
                    self._tool_in_cage = True
                t0s = cell.now_s()
                self._execute(rec, s.trajectory)
                t[f"{s.kind}_s"] = cell.now_s() - t0s
                if s.kind == "retract":
                    self._tool_in_cage = False
                if s.kind == "retract":  # the tie was reported already: add its retract
                    self._add_timing(rec, zone, order_of[i], t)
            else:
                self._tie_one(rec, zone, order_of[i], pos_of[i], plan, i, t)
        self._move_arm_to(rec, cell.q_survey, "survey")

    @staticmethod
    def _in_zone(y_m: float, band_m: float, seam_side: float) -> bool:
        """Within the zone's band, or within SEAM_MARGIN_M beyond its edge toward the zone
        tied before (`seam_side`: +1 left, -1 right, 0 none). The base's shift between
        zones is measured by odometry, which slips; a crossing the shift left out of both
        bands would never be tied, so the seam is overlapped and `_tied_in_other_zones`
        drops what the other zone tied already."""
        if abs(y_m) <= band_m / 2:
            return True
        return seam_side != 0.0 and 0.0 < y_m * seam_side <= band_m / 2 + SEAM_MARGIN_M

    def _tied_in_other_zones(self, rec: JobRecord, zone: int, seen_m: list[F64]) -> list[F64]:
        """Where the job's other zones journalled ties, in this zone's base frame.

        Each zone journals the odometry and every crossing it perceived (`seen_m`, base
        frame) at its capture. Odometry alone carries the other zone's ties over with its
        slip (a few cm over a zone shift); the crossings both zones saw pin the residual
        down: the median offset between this zone's crossings and the other zone's carried
        over, paired nearest to nearest within REGISTER_TOL_M (under half a bar spacing,
        so a pair never skips to the neighbouring crossing)."""
        odo = self.cell.base.odometry()
        here_inv = np.linalg.inv(odo.odom_T_base)
        self.journal.set_value(
            f"zone/{rec.job_id}/{zone}",
            {"odom": [odo.x_m, odo.y_m, odo.yaw_rad], "seen_m": [p.tolist() for p in seen_m]},
        )
        by_zone: dict[int, list[Any]] = {}
        for row in self.journal.ties(rec.job_id):
            if row.zone != zone:
                by_zone.setdefault(row.zone, []).append(row)
        now = np.asarray(seen_m, dtype=np.float64).reshape(-1, 3)
        out: list[F64] = []
        for j, rows in sorted(by_zone.items()):
            z = self.journal.get_value(f"zone/{rec.job_id}/{j}")
            if not (isinstance(z, dict) and len(z.get("odom", [])) == 3):
                log.warning(
                    "job %s: zone %d has no journalled odometry: not matched", rec.job_id, j
                )
                continue
            M = here_inv @ planar_T(*(float(v) for v in z["odom"]))

            def carry(pts: Any, M: F64 = M) -> F64:
                P = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
                return np.asarray(P @ M[:3, :3].T + M[:3, 3], dtype=np.float64)

            shift = _register(now, carry(z.get("seen_m", [])))
            log.info(
                "job %s zone %d: zone %d carried over by odometry, corrected by %s m",
                rec.job_id,
                zone,
                j,
                np.round(shift, 4).tolist(),
            )
            out.extend(carry([r.position_base_m for r in rows]) + shift)
        return out

    def _tie_one(
        self,
        rec: JobRecord,
        zone: int,
        order: int,
        pos: F64,
        plan: TyingPlan,
        i: int,
        timings: dict[str, float],
    ) -> None:
        cell = self.cell
        self._check(rec)
        q = np.asarray(cell.arm.joint_state().q_rad, dtype=np.float64)
        base_T_tcp = cell.robot.base_T_tcp(q)
        jord = self._jord.get((zone, order), order)
        self.journal.tie_started(rec.job_id, zone, jord, (pos[0], pos[1], pos[2]))
        t0 = cell.now_s()
        result = cell.tool.tie()
        timings["tie_s"] = cell.now_s() - t0
        timings["tool_cycle_s"] = result.cycle_time_s
        ir = IntersectionResult(
            zone=zone,
            order=order,
            base_T_tcp=base_T_tcp.tolist(),
            position_base_m=[float(v) for v in pos],
            tie=str(result.status.value),
            message=result.message,
            timings_s=dict(timings),
        )
        self.journal.tie_finished(
            rec.job_id,
            zone,
            jord,
            ir.tie,
            {"base_T_tcp": ir.base_T_tcp, "message": ir.message, "timings_s": ir.timings_s},
        )
        with self._lock:
            rec.results.intersections.append(ir)
            self._recount(rec)
            self._save(rec)
            self._emit(rec, "intersection", intersection=ir)
        if result.status is not TieStatus.OK:
            cell.arm.stop()
            # A tie the e-stop aborted fails the job as `estop`, not as a tool fault.
            self._check(rec)
            raise _Abort(JobState.FAILED, f"tool {result.status.value}: {result.message}")

    def _add_timing(self, rec: JobRecord, zone: int, order: int, t: dict[str, float]) -> None:
        with self._lock:
            for r in rec.results.intersections:
                if r.zone == zone and r.order == order and r.tie == "ok":
                    r.timings_s = dict(t)
                    row = {
                        "base_T_tcp": r.base_T_tcp,
                        "message": r.message,
                        "timings_s": r.timings_s,
                    }
                    jord = self._jord.get((zone, order), order)
                    self.journal.tie_finished(rec.job_id, zone, jord, r.tie, row)
            self._save(rec)

    @staticmethod
    def _recount(rec: JobRecord) -> None:
        done = sum(1 for r in rec.results.intersections if r.tie in ("ok", "unknown"))
        rec.progress = Progress(done=done, total=max(rec.progress.total, done))


def _register(now_m: F64, before_m: F64) -> F64:
    """Median offset from `before_m` to `now_m` over nearest-neighbour pairs closer than
    REGISTER_TOL_M; zero when fewer than 3 pairs (too little overlap to trust)."""
    if len(now_m) == 0 or len(before_m) == 0:
        return np.zeros(3)
    d = np.linalg.norm(now_m[:, None, :] - before_m[None, :, :], axis=2)
    j = np.argmin(d, axis=1)
    ok = d[np.arange(len(now_m)), j] <= REGISTER_TOL_M
    if int(ok.sum()) < 3:
        return np.zeros(3)
    return np.asarray(np.median(now_m[ok] - before_m[j[ok]], axis=0), dtype=np.float64)


def _result_from_row(row: Any) -> IntersectionResult:
    """A per-intersection result from its journal row ("started": the tool may have fired)."""
    res = row.result or {}
    started = row.status == "started"
    return IntersectionResult(
        zone=row.zone,
        order=row.order,
        base_T_tcp=res.get("base_T_tcp"),
        position_base_m=[float(v) for v in row.position_base_m],
        tie="unknown" if started else row.status,
        message="the service stopped during this tie: not tied again, inspect it"
        if started
        else res.get("message", ""),
        timings_s=res.get("timings_s", {}),
    )

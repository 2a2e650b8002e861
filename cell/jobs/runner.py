"""The job runner: one job at a time through its state machine, the rest queued.

`JobRunner` holds the queue and the worker thread, takes `submit`, `cancel` and the e-stop,
reports the cell state, and runs each job's steps (`dock`, `tie`, `move`) through its
`JobMachine` (`cell.jobs.states`: the transition table).

Safety and faults:
- E-stop (`set_estop(True)`): arm, base and tool are stopped at once from the caller's
  thread (the sim arm stops at its next control sample, a tie in progress is aborted and
  ends `aborted`), the tool gets no further trigger, the running job fails with reason
  `estop`, queued jobs are cancelled (reason `estop`) and no job is accepted until the
  e-stop is released; then nothing moves until a new job comes.
- A driver fault (protective stop, lost link, tool jam or missing wire) fails the job with
  the fault as its reason and leaves the arm stopped where it is.
- Cancel: a queued job is cancelled at once; a running one stops its motion and ends
  `cancelled`.

Every transition and every intersection outcome is journalled before its event is
published (`cell.journal`); at start-up the job that was running is resumed.

Over 500 lines on purpose: the queue, the worker thread and the e-stop share one lock and
its invariants (engage wins, a release never waits); the steps live in their own modules.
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
from typing import Any

import numpy as np

from cell.assembly import Cell
from cell.jobs.context import JobContext, RobotState, save_sim_state
from cell.jobs.dock import dock, tilt_survey
from cell.jobs.move import move_along
from cell.jobs.records import MoveRecord
from cell.jobs.site_zone import ZoneLink, site_zone
from cell.jobs.states import Aborted, AbortFlags, IllegalTransition, JobMachine
from cell.jobs.tie import ZoneOutcome, check_cage_tied, recount, results_from_rows, tie_zone
from cell.jobs.zones import grid_seen, seam_problem, view_height_m, zone_width_for
from cell.journal import Journal
from cell.schemas import (
    TERMINAL_STATES,
    BasePose,
    CageJobSpec,
    CellMode,
    CellState,
    DockSpec,
    JobEvent,
    JobRecord,
    JobState,
    TieSpec,
    ZoneJobSpec,
    parse_job_spec,
)
from rebar_common.errors import CellError, DriverError, JobError

log = logging.getLogger(__name__)

Publisher = Callable[[str, dict[str, Any]], None]

#: How long `cancel` and an e-stop release wait for the running job to wind down (s, wall).
WIND_DOWN_S = 5.0


class EstopEngaged(JobError):
    """A job was submitted while the e-stop is engaged."""

    code = "estop_engaged"


class EstopReleaseRefused(JobError):
    """An e-stop release that would not be safe now: a job is still stopping, or it was
    sent against an earlier engagement than the one in force."""

    code = "estop_release_refused"


class QueueFull(JobError):
    """A job was submitted while `jobs.max_queued` jobs are waiting."""

    code = "queue_full"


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
        self._publish: Publisher = publish or (lambda key, payload: None)
        #: Called with each zone's perception and plan (the demo's report).
        self.on_zone = on_zone
        #: Called with the cell time every control period while the base moves (the
        #: report logs the base's path); must not raise.
        self.on_base_motion: Callable[[float], None] | None = None
        #: Called with (job_id, phase) as each job state and docking sub-state starts
        #: (`docking`, `docking/perceiving`, ..., `moving`, `done`); a hook for tests and
        #: tools, errors are logged and ignored.
        self.on_phase: Callable[[str, str], None] | None = None
        #: Called with every job event (as published) after it was published; a hook for
        #: tests and tools, errors are logged and ignored.
        self.on_event: Callable[[dict[str, Any]], None] | None = None
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._jobs: dict[str, JobRecord] = {}
        self._queue: deque[str] = deque()
        self._seq: dict[str, int] = {}
        self._current: str | None = None
        self._flags = AbortFlags()
        self._faults: list[str] = []
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._resumed: set[str] = set()
        self._robot = RobotState()
        #: The cell's link to its site (`cell.site.link`): zone jobs need it.
        self.site: ZoneLink | None = None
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
        if isinstance(spec, ZoneJobSpec):
            if self.site is None:
                raise JobError("a zone job needs the cell to be part of a site (site.site_id)")
            # A zone job comes with its lease: refused here, before it is queued, without one.
            self.site.check_lease(spec)
        limits = self.cell.config.jobs
        with self._wake:
            if self._flags.estop.is_set():
                raise EstopEngaged("the e-stop is engaged: release it before submitting a job")
            waiting = sum(1 for j in self._queue if j != self._current)
            if waiting >= limits.max_queued:
                raise QueueFull(
                    f"{waiting} jobs are queued, the most the cell takes (jobs.max_queued = "
                    f"{limits.max_queued}): submit again when one has started or been cancelled"
                )
            # Finished jobs beyond jobs.keep_finished go, from memory and the journal.
            finished = sum(1 for r in self._jobs.values() if r.state in TERMINAL_STATES)
            if finished > limits.keep_finished:
                for jid in self.journal.prune_finished(limits.keep_finished):
                    self._jobs.pop(jid, None)
                    self._seq.pop(jid, None)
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
                self._machine(rec).finish(JobState.CANCELLED, "cancelled by request")
                return rec.model_copy(deep=True)
            self._flags.cancel.add(job_id)
        self.cell.arm.stop()
        self.cell.base.stop()
        # The runner ends the job at its next check (within one control period).
        self._wait_for(lambda: self._jobs[job_id].state in TERMINAL_STATES)
        return self.get(job_id)

    def engage_estop(self) -> int:
        """Set the e-stop flag at once (the job aborts at its next check); returns the epoch.

        Every press is a new engagement (a release sent before it is stale). The service
        calls this first, on the thread the request arrived on, then `stop_for_estop` on
        its e-stop thread to stop the devices.
        """
        epoch = self._flags.engage()
        log.error("e-stop engaged (epoch %d)", epoch)
        return epoch

    def stop_for_estop(self) -> CellState:
        """Stop arm, base and tool, cancel the queued jobs (the e-stop is engaged)."""
        # Stop first, bookkeeping after: these calls are bounded and never raise.
        self.cell.arm.stop()
        self.cell.base.stop()
        self.cell.tool.stop()
        with self._wake:
            for jid in list(self._queue):
                if jid != self._current:
                    self._queue.remove(jid)
                    self._machine(self._jobs[jid]).finish(JobState.CANCELLED, "estop")
            self._wake.notify_all()
        return self.cell_state()

    def set_estop(self, engage: bool, epoch: int | None = None) -> CellState:
        """Engage (stop everything, cancel the queue) or release the e-stop.

        Engage always wins. A release never waits on a job and applies only to the
        engagement it was sent against: `epoch` (the `estop_epoch` of the state the operator
        saw; None: the one in force when the release arrives). It is refused with
        `EstopReleaseRefused` while a job is still winding down, when the e-stop was engaged
        again since `epoch`, or when an engagement lands while the release resets the
        devices' faults.
        """
        if engage:
            self.engage_estop()
            return self.stop_for_estop()
        flags = self._flags
        with flags.estop_lock:
            if not flags.estop.is_set():
                return self.cell_state()
            current = flags.estop_epoch
        if epoch is not None and epoch != current:
            raise EstopReleaseRefused(
                f"release for e-stop epoch {epoch}, but the e-stop was engaged again "
                f"(epoch {current}): look at the cell and release that one"
            )
        with self._lock:
            running = self._running_job()
            busy = running.job_id if running is not None else None
        if busy is not None:
            raise EstopReleaseRefused(
                f"job {busy} is still stopping: release once it has ended (cell state "
                f"job_id is null)"
            )
        self._reset_faults()
        with flags.estop_lock:
            if flags.estop_epoch != current:
                raise EstopReleaseRefused(
                    f"the e-stop was engaged again (epoch {flags.estop_epoch}) while epoch "
                    f"{current} was being released: it stays engaged"
                )
            flags.estop.clear()
        log.warning("e-stop released (epoch %d)", current)
        return self.cell_state()

    def _running_job(self) -> JobRecord | None:
        """The current job's record while it has not ended (under the lock). A job whose
        record is terminal has wound down (its safe stop comes first): the worker clears
        `_current` just after publishing its end, and a client that saw the record end
        read the cell busy, or had its e-stop release refused, in between."""
        rec = self._jobs.get(self._current) if self._current else None
        return None if rec is None or rec.state in TERMINAL_STATES else rec

    def _wait_for(self, done: Callable[[], bool]) -> None:
        """Poll `done` (under the lock) for up to WIND_DOWN_S of wall time."""
        deadline = time.monotonic() + WIND_DOWN_S
        while time.monotonic() < deadline:
            with self._lock:
                if done():
                    return
            time.sleep(0.01)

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
        # The journal's faults were logged and the bad rows kept aside: acknowledged here.
        self.journal.clear_faults()

    @property
    def estop_engaged(self) -> bool:
        return self._flags.estop.is_set()

    def cell_state(self) -> CellState:
        cell = self.cell
        faults: list[str] = []
        q: list[float] = []
        qd: list[float] = []
        pose = None
        try:
            js = cell.arm.joint_state()
            q = [float(v) for v in js.q_rad]
            qd = [float(v) for v in js.qd_rad_s]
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
        faults.extend(self.journal.journal_faults)
        with self._lock:
            cur = self._running_job()
            queued = sum(1 for j in self._queue if j != self._current)
        if self._flags.estop.is_set():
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
            estop=self._flags.estop.is_set(),
            estop_epoch=self._flags.estop_epoch,
            job_id=cur.job_id if cur else None,
            job_state=cur.state if cur else None,
            queued=queued,
            joint_positions_rad=q,
            joint_velocities_rad_s=qd,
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
        payload = ev.model_dump(mode="json")
        try:
            self._publish(f"events/jobs/{rec.job_id}", payload)
        except Exception as err:  # publishing must never take the runner down
            log.error("publishing an event of job %s failed: %s", rec.job_id, err)
        if self.on_event is not None:
            try:
                self.on_event(payload)
            except Exception as err:
                log.error("on_event hook failed for job %s: %s", rec.job_id, err)

    def _phase(self, job_id: str, phase: str) -> None:
        if self.on_phase is not None:
            self.on_phase(job_id, phase)

    def _save(self, rec: JobRecord) -> None:
        with self._lock:
            rec.updated_s = time.time()
            self.journal.put_job(rec.model_dump(mode="json"))
            save_sim_state(self.cell, self.journal)

    def _machine(self, rec: JobRecord, resumed: bool = False) -> JobMachine:
        return JobMachine(
            rec,
            self._lock,
            self._save,
            lambda r: self._emit(r, "state"),
            resumed=resumed,
            on_phase=self._phase,
        )

    # -- the loop ------------------------------------------------------------------------

    def _loop(self) -> None:
        while True:
            with self._wake:
                while not self._stopping and not self._queue:
                    self._wake.wait(0.5)
                if self._stopping:
                    return
                job_id = self._queue[0]
                if self._flags.estop.is_set():
                    # Engaged while the job before this one was ending, before the e-stop
                    # thread reached the queue: the queue is cancelled, not run into it.
                    self._queue.popleft()
                    self._machine(self._jobs[job_id]).finish(JobState.CANCELLED, "estop")
                    continue
                self._current = job_id
                rec = self._jobs[job_id]
                resumed = job_id in self._resumed
                self._resumed.discard(job_id)
            machine = self._machine(rec, resumed)
            try:
                self._run(machine, resumed)
                state, reason = JobState.DONE, None
            except Aborted as ab:
                self._safe_stop()
                state, reason = ab.state, ab.reason
            except DriverError as err:
                self._safe_stop()
                self._faults.append(f"{err.code}: {err}")
                state = JobState.FAILED
                reason = "estop" if self._flags.estop.is_set() else f"{err.code}: {err}"
            except CellError as err:
                self._safe_stop()
                state = JobState.FAILED
                reason = "estop" if self._flags.estop.is_set() else f"{err.code}: {err}"
            except Exception as err:  # a bug must fail the job, not kill the runner
                self._safe_stop()
                log.error("job %s: internal error\n%s", job_id, traceback.format_exc())
                state = JobState.FAILED
                reason = f"internal_error: {type(err).__name__}: {err}"
            try:
                try:
                    machine.finish(state, reason)
                except IllegalTransition as err:  # done from a state that cannot end so
                    log.error("job %s: %s", job_id, err)
                    machine.finish(JobState.FAILED, f"{err.code}: {err}")
            finally:
                with self._wake:
                    if self._queue and self._queue[0] == job_id:
                        self._queue.popleft()
                    self._flags.cancel.discard(job_id)
                    self._current = None

    def _safe_stop(self) -> None:
        self.cell.arm.stop()
        self.cell.base.stop()
        self.cell.tool.stop()

    def _run(self, machine: JobMachine, resumed: bool) -> None:
        rec = machine.rec
        spec = parse_job_spec(rec.spec)
        # The base may have been moved since the last job: the cage is perceived anew.
        self._robot.cage_front = None
        self._robot.survey = None
        params = self.cell.perception.params
        if isinstance(spec, (TieSpec, CageJobSpec, ZoneJobSpec)):
            params = dataclasses.replace(params, order_method=spec.order_method)
        ctx = JobContext(
            cell=self.cell,
            journal=self.journal,
            machine=machine,
            flags=self._flags,
            robot=self._robot,
            save_record=self._save,
            emit_event=self._emit,
            params=params,
            on_base_motion=self.on_base_motion,
            on_zone=self.on_zone,
        )
        if resumed:
            log.warning("job %s: resuming from zone %d", rec.job_id, rec.zone)
            self._restore_finished_zones(rec)
        if isinstance(spec, DockSpec):
            dock(ctx, spec, 0)
        elif isinstance(spec, TieSpec):
            tie_zone(ctx, 0, spec.max_count, band_m=None)
        elif isinstance(spec, ZoneJobSpec):
            if self.site is None:
                raise JobError("a zone job needs the cell to be part of a site (site.site_id)")
            site_zone(ctx, spec, self.site)
        else:
            _cage(ctx, spec)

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
            ] + results_from_rows(self.journal, rec.job_id, rows)
            recount(rec)
            self._save(rec)


def _cage(ctx: JobContext, spec: CageJobSpec) -> None:
    """Dock and tie each zone, moving along the cage between them."""
    rec, lock = ctx.rec, ctx.machine.lock
    sign = -1.0 if spec.direction == "right" else 1.0
    width = spec.zone_width_m
    if spec.survey_tilt_deg is not None:
        # A resumed job faces its inclined layer as before, also on a move it finishes.
        tilt_survey(ctx, math.radians(spec.survey_tilt_deg), spec.standoff_m or ctx.cell.standoff_m)
    for zone in range(rec.zone, spec.zones):
        with lock:
            rec.zone = zone
            ctx.save()
        if rec.results.zones_done <= zone:  # a resumed job may have tied it already
            dock(ctx, spec, zone)
            if width is None:
                # Sized from the cell and the grid the docking saw, then kept in the job's
                # spec so a resumed job gets the same zones.
                width = _zone_width(ctx, spec)
                with lock:
                    rec.spec["zone_width_m"] = width
                    ctx.save()
            tie_zone(
                ctx,
                zone,
                spec.max_count,
                band_m=width,
                # The zone tied before lies on the side the base came from.
                seam_side=0.0 if zone == 0 else -sign,
                # Zone k's band lies k shifts along the cage frame (anchored on zone 0).
                lateral_m=sign * width,
                fail_unreachable=spec.unreachable == "fail",
            )
            with lock:
                rec.results.zones_done = zone + 1
                ctx.save()
        if zone + 1 < spec.zones:
            if width is None:  # resumed after the last tie of a zone: the width is kept
                raise JobError("cage job: no zone width in the resumed record")
            ctx.check()
            ctx.machine.transition(JobState.MOVING)
            move_along(ctx, zone, sign * width)
            with lock:
                rec.zone = zone + 1
                ctx.save()
            MoveRecord.clear(ctx.journal, ctx.job_id)
    # Never silently done: every crossing seen in a zone's band is tied or reported.
    check_cage_tied(ctx, spec.model_copy(update={"zone_width_m": width}))


def _zone_width(ctx: JobContext, spec: CageJobSpec) -> float:
    """The zone width from reach and view, its seam wide enough for the grid the last
    docking capture saw (`zones.zone_width_for`)."""
    seen = ctx.last_seen
    grid = None
    n_seen = 0 if seen is None else len(seen.result.intersections)
    survey = ctx.survey
    if seen is not None and n_seen >= 2:
        pts = np.asarray([i.point_cam for i in seen.result.intersections], dtype=np.float64)
        grid = grid_seen(pts, seen.base_T_cam, view_height_m(ctx.cell, survey))
    if spec.zones > 1:
        why = seam_problem(ctx.cell, grid, n_seen, survey)
        if why is not None:
            raise Aborted(
                JobState.FAILED,
                f"seam_unworkable: {why}; survey from farther (survey.tcp_distance_m), set "
                "zone_width_m, or tie the cage one zone per job",
            )
    width = zone_width_for(ctx.cell, grid, survey)
    log.info(
        "job %s: zones %.3f m wide (reach and view; grid seen: %s)",
        ctx.job_id,
        width,
        "unknown" if grid is None else f"{grid.spacing_m:.3f} m along the cage, {grid.rows} rows",
    )
    return width

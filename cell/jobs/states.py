"""The job state machine: which transitions are allowed, and the abort checkpoint.

Published states are `cell.schemas.JobState` (DESIGN §5); the table below is the one place
that says which may follow which. A `JobMachine` transition saves the record (journal
first) and then emits its `state` event; a transition the table does not allow raises
`IllegalTransition` and changes nothing. Aborting is separate: `checkpoint` raises
`Aborted` when the e-stop is engaged or the job was cancelled, and the steps call it
wherever they may stop (before a transition, every control period of a base move, before
and after each arm motion, before the tool fires).

Docking has its own sub-states (`DockPhase`) inside the published `docking` state:
perceive from the survey pose, estimate the plane, correct the base, perceive again. They
are not published as job states (clients and the JSON Schema keep the nine job states);
`JobRunner.on_phase` reports them, with every job state, as they start.

A resumed job (the journal said it was running when the service stopped) re-enters the
machine from the state it was journalled in, which may be any non-terminal one: its first
transition goes to one of `RESUME_ENTRY` (where the steps pick the job up again) or ends it.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping
from enum import StrEnum

from cell.schemas import TERMINAL_STATES, JobRecord, JobState
from rebar_common.errors import JobError

log = logging.getLogger(__name__)

S = JobState
_ENDS = frozenset({S.FAILED, S.CANCELLED})

#: state -> the states that may follow it. A state may always "follow" itself (a no-op:
#: nothing saved, nothing emitted). Failed and cancelled may follow every non-terminal
#: state; terminal states have no successors.
TRANSITIONS: Mapping[JobState, frozenset[JobState]] = {
    # dock and cage jobs dock first; a tie job perceives the zone in front of it.
    S.QUEUED: frozenset({S.DOCKING, S.PERCEIVING}) | _ENDS,
    # A dock job ends docked; a cage job perceives its zone once docked; a site zone job
    # docks where it stands (the cage surface for the clearance checks), then drives.
    S.DOCKING: frozenset({S.PERCEIVING, S.DONE, S.MOVING}) | _ENDS,
    S.PERCEIVING: frozenset({S.PLANNING}) | _ENDS,
    S.PLANNING: frozenset({S.TYING}) | _ENDS,
    # A tie job (and a cage job's last zone) ends after tying; a cage job moves on.
    S.TYING: frozenset({S.MOVING, S.DONE}) | _ENDS,
    # After the move the next zone is docked.
    S.MOVING: frozenset({S.DOCKING}) | _ENDS,
    S.DONE: frozenset(),
    S.FAILED: frozenset(),
    S.CANCELLED: frozenset(),
}

#: Where a resumed job may go first, whatever state it was journalled in: re-dock (cage,
#: dock), re-perceive (tie), finish an interrupted move (cage), or end (a cage job whose
#: zones were all done).
RESUME_ENTRY = frozenset({S.DOCKING, S.PERCEIVING, S.MOVING, S.DONE}) | _ENDS


class DockPhase(StrEnum):
    """The docking loop inside the `docking` job state."""

    PERCEIVING = "perceiving"  # the arm in the survey pose, one frame through perception
    ESTIMATING = "estimating"  # keypoints + SC-RANSAC -> heading and distance errors
    CORRECTING = "correcting"  # turn by the heading error, drive by the distance error


#: Dock phase -> the phases that may follow it (None: entering the loop). The loop leaves
#: after `estimating` (converged, or the estimate failed), after `correcting` on its last
#: iteration (out of iterations: the job fails with the residuals), or on an abort.
DOCK_TRANSITIONS: Mapping[DockPhase | None, frozenset[DockPhase]] = {
    None: frozenset({DockPhase.PERCEIVING}),
    DockPhase.PERCEIVING: frozenset({DockPhase.ESTIMATING}),
    DockPhase.ESTIMATING: frozenset({DockPhase.CORRECTING}),
    DockPhase.CORRECTING: frozenset({DockPhase.PERCEIVING}),
}


class IllegalTransition(JobError):
    """A job state change the transition table does not allow (a bug in a step)."""

    code = "illegal_transition"


class Aborted(Exception):
    """The job must stop now: the e-stop (ends `failed`, reason `estop`) or a cancel
    (ends `cancelled`), or a step ended it with a reason (`failed`)."""

    def __init__(self, state: JobState, reason: str) -> None:
        super().__init__(reason)
        self.state = state
        self.reason = reason


def allowed(src: JobState, dst: JobState, *, resumed: bool = False) -> bool:
    """Whether `dst` may follow `src` (`resumed`: the first transition of a resumed job)."""
    if src in TERMINAL_STATES:
        return False
    if src == dst:
        return True
    if resumed:
        return dst in RESUME_ENTRY
    return dst in TRANSITIONS[src]


def check_dock_phase(src: DockPhase | None, dst: DockPhase) -> None:
    if dst not in DOCK_TRANSITIONS[src]:
        raise IllegalTransition(f"docking: {src or 'start'} -> {dst} is not a docking step")


class AbortFlags:
    """What `checkpoint` looks at: the cell's e-stop and the jobs asked to cancel.

    `estop_epoch` counts engagements; it changes only under `estop_lock`, together with the
    flag, so a release can say which engagement it means and never clears a later one.
    """

    def __init__(self) -> None:
        self.estop = threading.Event()
        self.estop_lock = threading.Lock()
        self.estop_epoch = 0
        self.cancel: set[str] = set()

    def engage(self) -> int:
        """Engage the e-stop (again); returns the new epoch. Never blocks on a job."""
        with self.estop_lock:
            self.estop_epoch += 1
            self.estop.set()
            return self.estop_epoch


def checkpoint(flags: AbortFlags, job_id: str) -> None:
    """Raise `Aborted` at once when the e-stop is engaged or the job is cancelled."""
    if flags.estop.is_set():
        raise Aborted(JobState.FAILED, "estop")
    if job_id in flags.cancel:
        raise Aborted(JobState.CANCELLED, "cancelled by request")


class JobMachine:
    """One job's record through the table: every transition saves, then emits."""

    def __init__(
        self,
        rec: JobRecord,
        lock: threading.RLock,
        save: Callable[[JobRecord], None],
        emit: Callable[[JobRecord], None],
        *,
        resumed: bool = False,
        on_phase: Callable[[str, str], None] | None = None,
    ) -> None:
        self.rec = rec
        #: The runner's lock: record changes happen under it.
        self.lock = lock
        self._save = save
        self._emit = emit
        self._resumed = resumed
        self._on_phase = on_phase
        self._dock_phase: DockPhase | None = None

    @property
    def state(self) -> JobState:
        return self.rec.state

    def transition(self, state: JobState) -> None:
        """Move to `state` (a no-op when already there): save the record, then emit.
        Raises `IllegalTransition` when the table does not allow it."""
        with self.lock:
            src = self.rec.state
            if src == state:  # re-entered where it was (a resumed job picks up here)
                self._resumed = False
                return
            if not allowed(src, state, resumed=self._resumed):
                raise IllegalTransition(
                    f"job {self.rec.job_id}: {src} -> {state} is not an allowed transition"
                )
            self._resumed = False
            self._dock_phase = None
            self.rec.state = state
            self._save(self.rec)
            self._emit(self.rec)
        self._phase(str(state))

    def finish(self, state: JobState, reason: str | None) -> None:
        """End the job in a terminal `state` with `reason` (saved, then emitted)."""
        if state not in TERMINAL_STATES:
            raise IllegalTransition(f"job {self.rec.job_id}: {state} is not a terminal state")
        with self.lock:
            src = self.rec.state
            if not allowed(src, state, resumed=self._resumed):
                raise IllegalTransition(
                    f"job {self.rec.job_id}: {src} -> {state} is not an allowed transition"
                )
            self.rec.state = state
            self.rec.reason = reason
            self._save(self.rec)
            self._emit(self.rec)
        log.info("job %s %s%s", self.rec.job_id, state, f": {reason}" if reason else "")
        self._phase(str(state))

    def dock_phase(self, phase: DockPhase) -> None:
        """Enter a docking sub-state (only while `docking`)."""
        if self.rec.state != JobState.DOCKING:
            raise IllegalTransition(
                f"job {self.rec.job_id}: docking phase {phase} while {self.rec.state}"
            )
        check_dock_phase(self._dock_phase, phase)
        self._dock_phase = phase
        self._phase(f"{JobState.DOCKING}/{phase}")

    def _phase(self, name: str) -> None:
        if self._on_phase is None:
            return
        try:
            self._on_phase(self.rec.job_id, name)
        except Exception as err:  # a hook must never take the job down
            log.error("on_phase hook failed for job %s (%s): %s", self.rec.job_id, name, err)

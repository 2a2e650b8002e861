"""Jobs of the cell: the runner, the state machine and one module per step.

- `runner`: `JobRunner` (queue, worker thread, submit, cancel, e-stop, cell state);
- `states`: the transition table, `JobMachine` (a transition saves, then emits), the abort
  `checkpoint`, the docking sub-states;
- `context`: what the steps share (`JobContext`: arm and base moves with their clearance
  checks, perceiving from the survey pose);
- `dock`, `tie`, `move`: the steps (closed docking loop; perceive-plan-tie one zone; the
  shift to the next zone);
- `registration`: the cage frame, zone bands, seam registration against every earlier zone
  and the keep-out of tied and started crossings (pure functions);
- `records`: typed journal records of the runner.
"""

from cell.jobs.context import CAGE_FRONT_M, CONTROL_PERIOD_S, FRAME_MAX_AGE_S, RETRACT_M
from cell.jobs.registration import MATCH_TOL_M, REGISTER_TOL_M, SEAM_MARGIN_M
from cell.jobs.runner import EstopEngaged, EstopReleaseRefused, JobRunner, Publisher
from cell.jobs.states import TRANSITIONS, Aborted, DockPhase, IllegalTransition
from cell.jobs.tie import ZoneOutcome

__all__ = [
    "CAGE_FRONT_M",
    "CONTROL_PERIOD_S",
    "FRAME_MAX_AGE_S",
    "MATCH_TOL_M",
    "REGISTER_TOL_M",
    "RETRACT_M",
    "SEAM_MARGIN_M",
    "TRANSITIONS",
    "Aborted",
    "DockPhase",
    "EstopEngaged",
    "EstopReleaseRefused",
    "IllegalTransition",
    "JobRunner",
    "Publisher",
    "ZoneOutcome",
]

"""The move step: shift the base sideways along the cage to the next zone, in `moving`.

Turn a quarter toward the next zone, drive the zone width, turn back; where turning in
place would sweep the chassis too near the cage, back off first and drive back in last. The move is
journalled as it goes (`MoveRecord`: leg and progress within it, and the cage surface in
the move's start frame), so a service that dies mid-move finishes the same move after a
restart instead of starting it again, which would shift the next zone onto intersections
already tied; the rest of the move is clearance-checked against the journalled surface.
"""

from __future__ import annotations

import logging
import math

from cell.jobs.context import JobContext
from cell.jobs.records import MoveRecord
from motion.base_sweep import BaseLeg, BaseSweepCollision, end_pose
from motion.collision import CagePlane

log = logging.getLogger(__name__)


#: Back-offs tried, in order, when turning in place at the zone would sweep the chassis
#: too near the cage (an inclined layer's foot comes nearer the base than its survey
#: height): back off this far first, and drive back in after (m).
BACK_OFFS_M = (0.0, 0.15, 0.30)


def zone_shift_legs(lateral_m: float, back_off_m: float = 0.0) -> list[BaseLeg]:
    """Turn a quarter toward the side, drive `|lateral_m|`, turn back (+y is left); with
    a `back_off_m`, reverse that far first and drive it back in last."""
    quarter = math.copysign(math.pi / 2, lateral_m)
    legs = [BaseLeg("turn", quarter), BaseLeg("drive", abs(lateral_m)), BaseLeg("turn", -quarter)]
    if back_off_m > 0.0:
        legs = [BaseLeg("drive", -back_off_m), *legs, BaseLeg("drive", back_off_m)]
    return legs


def _clear_legs(ctx: JobContext, lateral_m: float, cage: CagePlane | None) -> list[BaseLeg]:
    """The shift's legs with the least back-off whose sweep clears the cage from the
    move's start (the same choice again when a restarted service finishes the move: the
    cage surface is the journalled one); the last refusal when none does."""
    err: BaseSweepCollision | None = None
    for back in BACK_OFFS_M:
        legs = zone_shift_legs(lateral_m, back)
        try:
            ctx.check_base_move(legs, cage)
        except BaseSweepCollision as e:
            err = e
            continue
        if back > 0.0:
            log.info("job %s: backing off %.2f m to turn clear of the cage", ctx.job_id, back)
        return legs
    assert err is not None
    raise err


def move_along(ctx: JobContext, zone: int, lateral_m: float) -> None:
    """Move from `zone` to the next one, `lateral_m` along the cage (finishing a move the
    journal says was under way)."""
    ctx.move_arm_to(ctx.q_survey, "survey")
    st = MoveRecord.read(ctx.journal, ctx.job_id)
    resumed = st is not None and st.zone == zone
    if st is None or not resumed:
        # The cage surface in the move's start frame goes into the journal, so a move
        # finished after a restart is checked against the same surface.
        st = MoveRecord.starting(zone, ctx.robot.cage_front)
        st.write(ctx.journal, ctx.job_id)
    legs = _clear_legs(ctx, lateral_m, st.cage_plane())
    if resumed and st.leg < len(legs):
        log.warning(
            "job %s: finishing the move after zone %d from leg %d (%.4f done)",
            ctx.job_id,
            zone,
            st.leg,
            st.done,
        )
    cage_start = st.cage_plane()
    first, done0 = st.leg, st.done
    if first < len(legs):
        # Where the base stands now, in the move's start frame.
        walked = [*legs[:first], BaseLeg(legs[first].kind, done0)]
        rest = [BaseLeg(legs[first].kind, legs[first].amount - done0)]
        ctx.check_base_move(rest + legs[first + 1 :], cage_start, start_xy_yaw=end_pose(walked))
    ctx.robot.cage_front = cage_start
    for k in range(first, len(legs)):
        already = done0 if k == first else 0.0
        at_leg = st.at(k, 0.0)

        def note(done: float, at_leg: MoveRecord = at_leg, already: float = already) -> None:
            at_leg.at(at_leg.leg, already + done).write(ctx.journal, ctx.job_id)
            ctx.save_sim_state()

        ctx.servo(legs[k].amount - already, legs[k].kind == "turn", progress=note)
        st.at(k + 1, 0.0).write(ctx.journal, ctx.job_id)
    # The cage surface as it stands from the next zone's base pose (it is re-perceived
    # there; this is what the arm's move to the survey pose is checked against).
    ctx.carry_cage(legs)
    ctx.save_sim_state()

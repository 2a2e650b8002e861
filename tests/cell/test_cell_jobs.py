"""The job runner in-process: docking residuals, camera mounts, failures with reasons; the
state machine's table, the docking sub-states, per-job perception parameters, and the
pure zone registration and journal records."""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from cell.assembly import CAGE_DISTANCE_M, DEFAULT_STANDOFF_M, build_cell
from cell.config import config_from_dict
from cell.jobs import JobRunner
from cell.journal import Journal
from cell.schemas import JobState

pytestmark = pytest.mark.timeout(300)

HALF = {"fx": 455.0, "fy": 455.0, "cx": 320.0, "cy": 180.0, "width": 640, "height": 360}
BASE_CAMERA = [[0, 0, 1, 0.05], [-1, 0, 0, 0], [0, -1, 0, 0.75], [0, 0, 0, 1]]


@pytest.fixture
def runner_factory(tmp_path: Path) -> Iterator[Any]:
    made: list[JobRunner] = []

    def make(
        camera: dict[str, Any] | None = None,
        robot: dict[str, Any] | None = None,
        drivers: dict[str, Any] | None = None,
        perception: dict[str, Any] | None = None,
        **kw: Any,
    ) -> JobRunner:
        cfg = config_from_dict(
            {
                "camera": {"intrinsics": HALF, **(camera or {})},
                "robot": robot or {},
                "drivers": drivers or {},
                "perception": perception or {},
            }
        )
        cell = build_cell(cfg, **kw)
        cell.connect()
        r = JobRunner(cell, Journal(tmp_path / f"j{len(made)}.sqlite"))
        r.start()
        made.append(r)
        return r

    yield make
    for r in made:
        r.shutdown()
        r.cell.close()
        r.journal.close()


def test_docking_fails_with_residuals_when_out_of_iterations(runner_factory: Any) -> None:
    r = runner_factory()
    rec = r.wait(r.submit({"kind": "dock", "max_iterations": 1}).job_id, 60)
    assert rec.state == JobState.FAILED
    assert "did not converge in 1 iterations" in (rec.reason or "")
    (d,) = rec.results.docking
    assert not d.ok and abs(d.heading_err_rad or 0) > math.radians(0.5)
    assert d.distance_err_m is not None


def test_dock_to_another_standoff(runner_factory: Any) -> None:
    r = runner_factory()
    rec = r.wait(r.submit({"kind": "dock", "standoff_m": 1.05}).job_id, 60)
    assert rec.state == JobState.DONE, rec.reason
    x = r.cell.world.world_T_base[0, 3]
    assert abs((CAGE_DISTANCE_M - x) - 1.05) < 0.02


def test_base_mounted_camera_cage_job(runner_factory: Any) -> None:
    r = runner_factory({"mount": "base", "mount_T_cam": BASE_CAMERA})
    rec = r.wait(r.submit({"kind": "cage", "zones": 2, "max_count": 3}).job_id, 120)
    assert rec.state == JobState.DONE, rec.reason
    assert rec.progress.done == 6 and rec.results.zones_done == 2
    assert all(d.ok for d in rec.results.docking)


def test_no_cage_in_view_fails_with_a_reason(runner_factory: Any) -> None:
    # Turned away from the cage: nothing to perceive.
    r = runner_factory(start_pose=(CAGE_DISTANCE_M - DEFAULT_STANDOFF_M, 0.0, math.pi / 2))
    rec = r.wait(r.submit({"kind": "tie"}).job_id, 60)
    assert rec.state == JobState.FAILED and "perception" in (rec.reason or "")
    rec = r.wait(r.submit({"kind": "dock"}).job_id, 60)
    assert rec.state == JobState.FAILED and "docking" in (rec.reason or "")


def test_max_count_and_journal_before_events(runner_factory: Any) -> None:
    r = runner_factory()
    seen: list[tuple[str, int]] = []

    def publish(key: str, ev: dict[str, Any]) -> None:
        if ev["type"] == "intersection":
            ix = ev["intersection"]
            rows = {row.order: row.status for row in r.journal.ties(ev["job_id"])}
            seen.append((rows.get(ix["order"], "missing"), ix["order"]))

    r._publish = publish
    rec = r.wait(r.submit({"kind": "tie", "max_count": 3}).job_id, 60)
    assert rec.state == JobState.DONE and rec.progress.done == 3
    assert [s for s, _ in seen] == ["ok", "ok", "ok"]


def test_resumed_job_never_overwrites_a_journalled_tie(tmp_path: Path) -> None:
    from cell.schemas import JobRecord

    j = Journal(tmp_path / "resume.sqlite")
    rec = JobRecord(
        job_id="r1",
        kind="tie",
        spec={"kind": "tie", "max_count": 3},
        state=JobState.TYING,
        created_s=0.0,
        updated_s=0.0,
    )
    j.put_job(rec.model_dump(mode="json"))
    # Tied before the "restart", somewhere the new perception does not see, under order 0.
    j.tie_started("r1", 0, 0, (5.0, 5.0, 5.0))
    j.tie_finished("r1", 0, 0, "ok", {"message": "", "timings_s": {}})
    cfg = config_from_dict({"camera": {"intrinsics": HALF}})
    cell = build_cell(cfg)
    cell.connect()
    r = JobRunner(cell, j)
    r.start()
    try:
        done = r.wait("r1", 60)
        assert done.state == JobState.DONE, done.reason
        rows = j.ties("r1")
        far = [row for row in rows if row.position_m == (5.0, 5.0, 5.0)]
        assert len(far) == 1 and far[0].order == 0 and far[0].status == "ok"
        # max_count 3 counts the one tied before: two new ties, under fresh keys.
        assert sum(1 for row in rows if row.status == "ok") == 3
        assert len({row.order for row in rows}) == 3
    finally:
        r.shutdown()
        cell.close()
        j.close()


def test_base_move_that_would_sweep_into_the_cage_is_refused(runner_factory: Any) -> None:
    # A chassis 0.85 m long in front of its turning centre and 2.0 m wide clears the cage
    # while docked (about 0.13 m) and through the small docking turns, but its front corners
    # (1.31 m from the centre) would swing into the bars on the quarter turn toward the
    # next zone, even after the longest back-off (0.30 m): the job must fail there, before
    # the base starts that move.
    r = runner_factory(robot={"footprint": {"front_m": 0.85, "half_width_m": 1.0}})
    rec = r.wait(r.submit({"kind": "cage", "zones": 2, "max_count": 2}).job_id, 120)
    assert rec.state == JobState.FAILED
    assert "base_sweep_collision" in (rec.reason or "") and "chassis_corner" in (rec.reason or "")
    assert rec.results.zones_done == 1 and rec.progress.done == 2
    assert all(d.ok for d in rec.results.docking)
    # Refused before moving: still facing the cage (no quarter turn started).
    yaw = math.atan2(r.cell.world.world_T_base[1, 0], r.cell.world.world_T_base[0, 0])
    assert abs(yaw) < math.radians(1.0)
    # The default chassis passes the same check on the same job.
    r2 = runner_factory()
    rec2 = r2.wait(r2.submit({"kind": "cage", "zones": 2, "max_count": 1}).job_id, 120)
    assert rec2.state == JobState.DONE, rec2.reason


def test_a_chassis_that_cannot_turn_in_place_backs_off_first(runner_factory: Any) -> None:
    # Corners 0.97 m from the turning centre would swing into the bars on the quarter
    # turn from the 1.0 m stand-off; backing off 0.15 m first clears them.
    r = runner_factory(robot={"footprint": {"front_m": 0.88, "half_width_m": 0.40}})
    x_docked: list[float] = []
    seen_x: list[float] = []

    def on_phase(_job: str, phase: str) -> None:
        if phase == "moving":
            x_docked.append(float(r.cell.world.world_T_base[0, 3]))

    def on_motion(_t: float) -> None:
        seen_x.append(float(r.cell.world.world_T_base[0, 3]))

    r.on_phase = on_phase
    r.on_base_motion = on_motion
    rec = r.wait(r.submit({"kind": "cage", "zones": 2, "max_count": 2}).job_id, 120)
    assert rec.state == JobState.DONE, rec.reason
    assert rec.results.zones_done == 2 and rec.progress.done == 4
    # The base went back from the cage before it turned, by the first back-off that clears.
    assert x_docked and min(seen_x) == pytest.approx(x_docked[0] - 0.15, abs=0.02)


@pytest.mark.parametrize(
    ("dy_m", "odometry_scale_error"),
    [
        # A column of crossings 5 mm inside zone 0's band edge, and odometry that reads 3 %
        # long (the base drives 13 mm short): zone 1 sees that column inside its own band.
        (0.07, 0.03),
        # A column 5 mm outside zone 0's band edge, odometry 3 % short (the base drives
        # 14 mm too far): the column falls outside zone 1's band as well.
        (0.079, -0.03),
        # 12 % long: zone 0's ties carried over by odometry alone land 5 cm off, further
        # than the matching tolerance; the crossings both zones saw correct it.
        (0.07, 0.12),
    ],
)
def test_cage_seam_under_odometry_slip_ties_every_crossing_once(
    runner_factory: Any, dy_m: float, odometry_scale_error: float
) -> None:
    import numpy as np

    from cell.assembly import START_OFFSET

    dx, _, yaw = START_OFFSET
    r = runner_factory(
        start_pose=(CAGE_DISTANCE_M - DEFAULT_STANDOFF_M + dx, dy_m, yaw),
        drivers={"base": {"params": {"noise": {"v_scale_error": odometry_scale_error}}}},
    )
    # The band edges above are those of 0.45 m zones (the default is sized from the cell).
    rec = r.wait(r.submit({"kind": "cage", "zones": 2, "zone_width_m": 0.45}).job_id, 300)
    assert rec.state == JobState.DONE, rec.reason
    # Ground truth: where the simulated tool actually fired, in the world.
    tcp = np.array([0.0, 0.0, r.cell.config.robot.tcp_offset_m, 1.0])
    world = np.array([(T @ tcp)[:3] for T in r.cell.tool.world_T_flange_at_ties])
    gaps = np.linalg.norm(world[:, None] - world[None], axis=2) + 9.0 * np.eye(len(world))
    assert gaps.min() > 0.1, "a crossing was tied twice"
    # The cage runs along world y with 0.15 m columns: two zones of 0.45 m tie five or six
    # neighbouring columns (as the grid falls), none left out at the seam, every
    # crossing of each column tied.
    columns = np.unique(np.round(world[:, 1] / 0.15))
    assert len(columns) >= 5 and np.all(np.diff(columns) == 1), columns
    rows = np.unique(np.round(world[:, 2] / 0.15))
    skipped = [i for i in rec.results.intersections if i.tie == "skipped"]
    assert not skipped, [i.message for i in skipped]
    assert len(world) == rec.progress.done == len(columns) * len(rows)
    # Where zone 1 saw zone 0's seam column inside its band, it left it out.
    assert (rec.results.tied_in_other_zone > 0) == (odometry_scale_error > 0)


def test_cage_job_with_the_shipped_onnx_detector(runner_factory: Any) -> None:
    # The YOLO-format model reports boxes only; docking and the pose stage get the bar
    # diameter from the pipeline's own measurement of the layer.
    r = runner_factory(perception={"detector": "onnx"})
    assert type(r.cell.perception.detector).__name__ == "OnnxDetector"
    rec = r.wait(r.submit({"kind": "cage", "zones": 2, "max_count": 2}).job_id, 200)
    assert rec.state == JobState.DONE, rec.reason
    assert rec.progress.done == 4 and all(d.ok for d in rec.results.docking)
    assert r.cell.perception.last_bar_diameter_m is not None


# -- the state machine ---------------------------------------------------------------------


def _machine(state: JobState, resumed: bool = False) -> tuple[Any, list[str]]:
    import threading

    from cell.jobs.states import JobMachine
    from cell.schemas import JobRecord

    log: list[str] = []
    rec = JobRecord(
        job_id="m", kind="cage", spec={"kind": "cage"}, state=state, created_s=0.0, updated_s=0.0
    )
    m = JobMachine(
        rec,
        threading.RLock(),
        lambda r: log.append(f"save {r.state}"),
        lambda r: log.append(f"emit {r.state}"),
        resumed=resumed,
    )
    return m, log


def test_transition_table_covers_every_state_and_ends_only_in_terminal_ones() -> None:
    from cell.jobs.states import TRANSITIONS
    from cell.schemas import TERMINAL_STATES

    assert set(TRANSITIONS) == set(JobState)
    for src, dsts in TRANSITIONS.items():
        if src in TERMINAL_STATES:
            assert not dsts
        else:
            assert {JobState.FAILED, JobState.CANCELLED} <= dsts
    # A cage job's path through two zones is allowed step by step.
    path = [
        "queued",
        "docking",
        "perceiving",
        "planning",
        "tying",
        "moving",
        "docking",
        "perceiving",
        "planning",
        "tying",
        "done",
    ]
    for a, b in itertools.pairwise(path):
        assert JobState(b) in TRANSITIONS[JobState(a)], (a, b)


def test_a_transition_saves_then_emits_and_an_illegal_one_raises() -> None:
    from cell.jobs.states import IllegalTransition

    m, log = _machine(JobState.QUEUED)
    m.transition(JobState.PERCEIVING)
    m.transition(JobState.PERCEIVING)  # no-op: nothing saved or emitted
    assert log == ["save perceiving", "emit perceiving"]
    with pytest.raises(IllegalTransition, match="perceiving -> moving"):
        m.transition(JobState.MOVING)
    assert m.state == JobState.PERCEIVING and len(log) == 2
    with pytest.raises(IllegalTransition):
        m.finish(JobState.DONE, None)  # a job does not end done while perceiving
    m.finish(JobState.CANCELLED, "cancelled by request")
    assert m.rec.reason == "cancelled by request"
    with pytest.raises(IllegalTransition):
        m.transition(JobState.DOCKING)  # nothing follows a terminal state


def test_a_resumed_job_re_enters_where_its_steps_pick_it_up() -> None:
    from cell.jobs.states import IllegalTransition

    m, _ = _machine(JobState.PLANNING, resumed=True)
    m.transition(JobState.DOCKING)  # a cage job re-docks, from whatever state
    m2, _ = _machine(JobState.TYING, resumed=True)
    m2.transition(JobState.MOVING)  # ... or finishes its move
    m3, _ = _machine(JobState.PERCEIVING, resumed=True)
    m3.transition(JobState.PERCEIVING)  # re-entered where it was
    m3.transition(JobState.PLANNING)  # then the table applies
    m4, _ = _machine(JobState.TYING, resumed=True)
    with pytest.raises(IllegalTransition):
        m4.transition(JobState.PLANNING)


def test_checkpoint_raises_on_estop_and_cancel_only() -> None:
    from cell.jobs.states import Aborted, AbortFlags, checkpoint

    flags = AbortFlags()
    checkpoint(flags, "a")
    flags.cancel.add("a")
    checkpoint(flags, "b")
    with pytest.raises(Aborted) as ab:
        checkpoint(flags, "a")
    assert ab.value.state == JobState.CANCELLED
    flags.estop.set()
    with pytest.raises(Aborted) as ab:
        checkpoint(flags, "b")
    assert ab.value.state == JobState.FAILED and ab.value.reason == "estop"


def test_dock_job_goes_through_the_docking_phases(runner_factory: Any) -> None:
    r = runner_factory()
    phases: list[str] = []
    r.on_phase = lambda job_id, phase: phases.append(phase)
    rec = r.wait(r.submit({"kind": "dock"}).job_id, 60)
    assert rec.state == JobState.DONE, rec.reason
    assert phases[:3] == ["docking", "docking/perceiving", "docking/estimating"]
    assert phases[-2:] == ["docking/estimating", "done"]
    corrections = [k for k, p in enumerate(phases) if p == "docking/correcting"]
    assert all(phases[k + 1] == "docking/perceiving" for k in corrections)
    assert len(corrections) == rec.results.docking[0].iterations - 1


def test_a_jobs_perception_parameters_never_change_the_shared_front_end(
    runner_factory: Any,
) -> None:
    r = runner_factory()
    shared = r.cell.perception.params
    rec = r.wait(r.submit({"kind": "tie", "max_count": 1, "order_method": "pixel"}).job_id, 60)
    assert rec.state == JobState.DONE, rec.reason
    assert r.cell.perception.params is shared and shared.order_method == "plane"
    job_pipe = r.cell.perception_for(dataclasses.replace(shared, order_method="pixel"))
    assert job_pipe is not r.cell.perception and job_pipe.params.order_method == "pixel"
    assert r.cell.perception_for(shared) is r.cell.perception


# -- registration and journal records (pure) -----------------------------------------------


def test_zone_band_with_seam_margin() -> None:
    from cell.jobs.registration import SEAM_MARGIN_M, in_zone

    assert in_zone(0.2, 0.45, 0.0) and not in_zone(0.24, 0.45, 0.0)
    assert in_zone(0.225 + SEAM_MARGIN_M - 1e-6, 0.45, 1.0)  # toward the zone before
    assert not in_zone(-0.24, 0.45, 1.0)  # not on the other side


def test_register_is_the_median_offset_of_pairs_and_zero_without_overlap() -> None:
    import numpy as np

    from cell.jobs.registration import register

    before = np.array([[1.0, y, 0.5] for y in (0.0, 0.15, 0.3, 0.45)])
    now = before + np.array([0.0, 0.03, 0.0])
    np.testing.assert_allclose(register(now, before), [0.0, 0.03, 0.0], atol=1e-12)
    np.testing.assert_allclose(register(now[:2], before[:2]), np.zeros(3))
    np.testing.assert_allclose(register(now + 1.0, before), np.zeros(3))


def test_journal_orders_never_reuse_a_journalled_key() -> None:
    from cell.jobs.registration import journal_orders

    assert journal_orders([0, 1, 2], {0, 5}) == {0: 10000}
    assert journal_orders([0, 1], {0, 1, 10000}) == {0: 10001, 1: 10002}


def test_move_record_is_the_journal_format_and_a_bad_one_raises() -> None:
    from cell.jobs.records import JournalRecordError, MoveRecord, ZoneCapture

    old = {"zone": 0, "leg": 1, "done": 0.25, "cage": [[1.0, 0.0, 0.5], [-1.0, 0.0, 0.0]]}
    rec = MoveRecord.from_json(old)
    assert rec is not None and rec.to_json() == old
    assert rec.cage_plane() is not None
    assert MoveRecord.from_json(None) is None
    with pytest.raises(JournalRecordError):
        MoveRecord.from_json({"zone": 0, "done": 0.1})
    assert ZoneCapture.from_json({"odom": [0.0, 1.0]}) is None
    cap = ZoneCapture.from_json({"odom": [0.0, 1.0, 0.1], "seen_m": [[1.0, 0.0, 0.5]]})
    assert cap is not None and cap.to_json() == {
        "odom": [0.0, 1.0, 0.1],
        "seen_m": [[1.0, 0.0, 0.5]],
    }

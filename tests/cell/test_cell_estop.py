"""E-stop semantics under the races an independent tester found (issue 18 items 1, 4, 5).

Every interleaving is forced with events and hooks (the e-stop is engaged from inside the
call it must win against), never with sleeps; every wait is bounded.
"""

from __future__ import annotations

import json
import threading
from typing import Any

import numpy as np
import pytest

import drivers.sim.twins.arm as sim_arm_module
from cell.jobs import EstopReleaseRefused
from cell.service import CellClient, RemoteError
from drivers.interfaces import TieStatus

SCALE = 10.0

pytestmark = pytest.mark.timeout(180)


def _service(make_service: Any, job_watch: Any) -> tuple[Any, Any, Any]:
    svc, client = make_service(time_scale=SCALE)
    return svc, client, job_watch(svc.runner)


def test_an_estop_during_the_journal_write_before_the_trigger_never_ties(
    make_service: Any, job_watch: Any
) -> None:
    """The e-stop lands after the runner's last check, while it journals `started`: the
    tool must not be triggered (before: a full tie ran)."""
    svc, client, _watch = _service(make_service, job_watch)
    tool, journal = svc.cell.tool, svc.runner.journal
    tie_started = journal.tie_started
    calls = {"n": 0}

    def engage_during_write(*args: Any, **kw: Any) -> Any:
        calls["n"] += 1
        out = tie_started(*args, **kw)
        if calls["n"] == 2:
            svc.runner.set_estop(True)
        return out

    journal.tie_started = engage_during_write
    job = client.submit({"kind": "tie"})
    rec = client.follow(job["job_id"], 60.0)
    assert rec["state"] == "failed" and rec["reason"] == "estop"
    assert tool.ties_done == 1
    assert tool.aborted_ties == 0  # no cycle was ever started for the second crossing
    last = rec["results"]["intersections"][-1]
    assert last["tie"] == TieStatus.ABORTED.value and last["timings_s"]["tool_cycle_s"] == 0.0


def test_an_estop_during_trajectory_checking_never_moves_the_arm(
    make_service: Any, job_watch: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The e-stop lands while the arm driver checks the trajectory against its limits
    (before: the driver cleared its stop flag after the check and ran the whole motion)."""
    svc, client, _watch = _service(make_service, job_watch)
    arm = svc.cell.arm
    check = sim_arm_module.check_trajectory
    results: list[Any] = []
    fired = threading.Event()

    def engage_while_checking(traj: Any, *args: Any, **kw: Any) -> None:
        check(traj, *args, **kw)
        if "approach" in traj.label and not fired.is_set():
            fired.set()
            svc.runner.set_estop(True)

    execute = arm.execute

    def recording(traj: Any, *args: Any, **kw: Any) -> Any:
        res = execute(traj, *args, **kw)
        results.append(res)
        return res

    monkeypatch.setattr(sim_arm_module, "check_trajectory", engage_while_checking)
    arm.execute = recording
    job = client.submit({"kind": "tie"})
    rec = client.follow(job["job_id"], 60.0)
    assert fired.is_set(), "no approach was planned"
    assert rec["state"] == "failed" and rec["reason"] == "estop"
    stopped = [r for r in results if "approach" in r.label]
    assert stopped and stopped[-1].reason == "stopped" and stopped[-1].n_sent == 0
    assert svc.cell.tool.ties_done == 0


def test_a_release_never_waits_on_a_job_and_a_later_estop_stays_engaged(
    make_service: Any, job_watch: Any
) -> None:
    """Before: a release sent while a job ran blocked for up to 5 s, and an e-stop arriving
    meanwhile was cleared when the release woke up (22-27 ms after it was engaged)."""
    svc, client, watch = _service(make_service, job_watch)
    job = client.submit({"kind": "tie"})
    watch.wait_ties(job["job_id"], 1)
    seen = client.state()
    assert not seen["estop"]
    # The release is sent against the state seen (no e-stop, epoch N) and the e-stop is
    # pressed while it is on its way: whichever the cell handles first, the e-stop stays.
    releaser = CellClient(svc.config.cell_id, list(svc.config.zenoh.listen), timeout_s=30.0)
    replies: list[Any] = []

    def release() -> None:
        try:
            replies.append(releaser.estop(False, epoch=seen["estop_epoch"]))
        except RemoteError as err:
            replies.append(err)

    thread = threading.Thread(target=release, daemon=True)
    thread.start()
    assert client.estop(True)["estop"]
    thread.join(30.0)
    releaser.close()
    assert not thread.is_alive() and replies
    if isinstance(replies[0], RemoteError):  # it came after the press: refused as stale
        assert replies[0].code == "estop_release_refused"
    else:  # it came first: nothing was engaged yet, and it did not wait for the job
        assert not replies[0]["estop"] and replies[0]["job_id"] == job["job_id"]
    rec = client.follow(job["job_id"], 30.0)
    assert rec["state"] == "failed" and rec["reason"] == "estop"
    assert client.state()["estop"]
    with pytest.raises(RemoteError) as ei:
        client.submit({"kind": "tie"})
    assert ei.value.code == "estop_engaged"


def test_a_release_while_the_job_winds_down_is_refused_not_waited(
    make_service: Any, job_watch: Any
) -> None:
    svc, client, watch = _service(make_service, job_watch)
    runner, arm = svc.runner, svc.cell.arm
    job = client.submit({"kind": "tie"})
    watch.wait_ties(job["job_id"], 1)
    # Hold the job in its wind-down (its safe stop) until the test lets it go.
    hold, in_stop = threading.Event(), threading.Event()
    stop = arm.stop

    def slow_stop() -> bool:
        if threading.current_thread() is runner._thread:
            in_stop.set()
            assert hold.wait(30.0)
        return stop()

    arm.stop = slow_stop
    try:
        runner.set_estop(True)
        assert in_stop.wait(30.0), "the job never reached its safe stop"
        with pytest.raises(EstopReleaseRefused, match="still stopping"):
            runner.set_estop(False)
        assert runner.estop_engaged
    finally:
        hold.set()
        arm.stop = stop
    rec = client.follow(job["job_id"], 30.0)
    assert rec["state"] == "failed" and rec["reason"] == "estop"
    assert not runner.set_estop(False).estop


def test_a_release_applies_only_to_the_engagement_it_was_sent_against(
    make_service: Any,
) -> None:
    _svc, client = make_service(time_scale=SCALE)
    first = client.estop(True)
    seen_epoch = first["estop_epoch"]
    second = client.estop(True)  # someone else presses the button again
    assert second["estop_epoch"] == seen_epoch + 1
    with pytest.raises(RemoteError) as ei:
        client.request("api/estop", json.dumps({"engage": False, "epoch": seen_epoch}))
    assert ei.value.code == "estop_release_refused"
    assert client.state()["estop"]
    released = client.request("api/estop", json.dumps({"engage": False, "epoch": seen_epoch + 1}))
    assert not released["estop"]


def test_an_engage_landing_while_a_release_resets_faults_wins(make_service: Any) -> None:
    svc, client = make_service(time_scale=SCALE)
    runner, tool = svc.runner, svc.cell.tool
    runner.set_estop(True)
    clear = tool.clear_fault

    def engage_meanwhile() -> None:
        runner.set_estop(True)
        clear()

    tool.clear_fault = engage_meanwhile
    try:
        with pytest.raises(EstopReleaseRefused, match="engaged again"):
            runner.set_estop(False)
    finally:
        tool.clear_fault = clear
    assert runner.estop_engaged and client.state()["estop"]


@pytest.mark.timeout(60)
def test_the_engage_path_is_not_queued_behind_slow_requests(make_service: Any) -> None:
    """Before: four slow requests held the four shared API workers and an engage took
    4.2-4.7 s to answer while the job kept tying."""
    svc, client = make_service(time_scale=SCALE)
    runner = svc.runner
    gate, entered = threading.Event(), threading.Semaphore(0)
    get = runner.get

    def slow_get(job_id: str) -> Any:
        entered.release()
        gate.wait(30.0)
        return get(job_id)

    job = client.submit({"kind": "dock"})
    runner.get = slow_get
    endpoints = list(svc.config.zenoh.listen)
    clients = [CellClient(svc.config.cell_id, endpoints, timeout_s=30.0) for _ in range(6)]
    threads = [threading.Thread(target=c.job, args=(job["job_id"],), daemon=True) for c in clients]
    try:
        for t in threads:
            t.start()
        for _ in range(4):  # every shared worker is now blocked in a slow request
            assert entered.acquire(timeout=30.0)
        state = client.estop(True)  # answered while they all still block
        assert state["estop"] and runner.estop_engaged
        assert not gate.is_set()
    finally:
        gate.set()
        runner.get = get
        for t in threads:
            t.join(30.0)
        for c in clients:
            c.close()


def test_cell_state_carries_joint_velocities(make_service: Any) -> None:
    svc, client = make_service(time_scale=SCALE)
    world = svc.cell.world
    q = world.arm_state.q_rad.copy()
    qd = np.array([0.1, -0.2, 0.3, 0.0, 0.05, -0.05])
    world.set_arm_state(q, qd, world.clock.now_s())
    state = svc.runner.cell_state()
    np.testing.assert_allclose(state.joint_velocities_rad_s, qd)
    assert len(state.joint_positions_rad) == 6
    world.set_arm_state(q, np.zeros(6), world.clock.now_s())
    assert client.state()["joint_velocities_rad_s"] == [0.0] * 6


def test_a_release_right_after_the_job_record_ends_is_not_refused(
    make_service: Any, job_watch: Any
) -> None:
    """The worker publishes a job's end, then clears its current job: a client that saw
    the record end and released at once was refused "still stopping" in between (a CI
    run on a loaded machine hit it). That window, held open: the record terminal, the
    job still the runner's current one; the release goes through."""
    svc, client, watch = _service(make_service, job_watch)
    runner = svc.runner
    job = client.submit({"kind": "tie"})
    watch.wait_ties(job["job_id"], 1)
    runner.set_estop(True)
    rec = client.follow(job["job_id"], 30.0)
    assert rec["state"] == "failed" and rec["reason"] == "estop"
    with runner._lock:
        runner._current = job["job_id"]  # the window before the worker clears it
    try:
        assert not runner.set_estop(False).estop
    finally:
        with runner._lock:
            runner._current = None

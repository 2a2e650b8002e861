"""Cancel, e-stop and driver faults in the middle of a job, over zenoh on loopback.

The sim clock runs at 10x real time here, so a zone takes a few seconds of wall time and a
request can land mid-job. Tests wait on the runner's events (`JobWatch`), not on sleeps;
stillness is checked over sim time; every wait is bounded.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from cell.service import RemoteError
from drivers.interfaces import TieStatus

SCALE = 10.0
#: Sim time over which "nothing moves" is checked (0.3 s of wall time at SCALE).
STILL_SIM_S = 3.0

pytestmark = pytest.mark.timeout(180)


def sim_sleep(svc: Any, sim_s: float) -> None:
    svc.cell.world.clock.sleep_s(sim_s)


def _arm_is_still(svc: Any, sim_s: float = STILL_SIM_S) -> bool:
    q0 = svc.cell.arm.joint_state().q_rad.copy()
    sim_sleep(svc, sim_s)
    q1 = svc.cell.arm.joint_state().q_rad
    return bool(np.allclose(q0, q1, atol=1e-9)) and not svc.cell.arm.status().executing


def _service(make_service: Any, job_watch: Any) -> tuple[Any, Any, Any]:
    svc, client = make_service(time_scale=SCALE)
    return svc, client, job_watch(svc.runner)


def test_cancel_mid_job(make_service: Any, job_watch: Any) -> None:
    svc, client, watch = _service(make_service, job_watch)
    job = client.submit({"kind": "tie"})
    queued = client.submit({"kind": "tie"})
    watch.wait_ties(job["job_id"], 1)
    # A queued job is cancelled at once.
    q = client.cancel(queued["job_id"])
    assert q["state"] == "cancelled" and q["reason"]
    rec = client.cancel(job["job_id"])
    assert rec["state"] == "cancelled" and rec["reason"]
    n_ok = sum(1 for i in rec["results"]["intersections"] if i["tie"] == "ok")
    assert 1 <= n_ok < rec["progress"]["total"]
    assert _arm_is_still(svc)
    ties_after = svc.cell.tool.ties_done
    sim_sleep(svc, STILL_SIM_S)
    assert svc.cell.tool.ties_done == ties_after


@pytest.mark.parametrize("path", ["queryable", "subscriber"])
def test_estop_mid_job(make_service: Any, job_watch: Any, path: str) -> None:
    svc, client, watch = _service(make_service, job_watch)
    job = client.submit({"kind": "tie"})
    waiting = client.submit({"kind": "dock"})
    watch.wait_ties(job["job_id"], 1)
    if path == "queryable":
        state = client.estop(True)
        assert state["estop"] and state["mode"] == "estop"
    else:
        client.session.put(f"{client.prefix}/estop", b"")
    rec = client.follow(job["job_id"], 10.0)
    assert rec["state"] == "failed" and rec["reason"] == "estop"
    w = client.job(waiting["job_id"])
    assert w["state"] == "cancelled" and w["reason"] == "estop"
    ties = svc.cell.tool.ties_done
    assert _arm_is_still(svc)
    assert svc.cell.base.status().v_mps == pytest.approx(0.0, abs=1e-6)
    assert client.state()["mode"] == "estop"
    # Nothing is accepted while engaged.
    with pytest.raises(RemoteError) as ei:
        client.submit({"kind": "tie"})
    assert ei.value.code == "estop_engaged"
    # Released: still nothing moves until a new job comes.
    assert not client.estop(False)["estop"]
    assert _arm_is_still(svc) and svc.cell.tool.ties_done == ties
    again = client.follow(client.submit({"kind": "tie", "max_count": 1})["job_id"], 60.0)
    assert again["state"] == "done", again["reason"]
    assert svc.cell.tool.ties_done == ties + 1


def test_a_queued_job_is_cancelled_when_the_estop_lands_before_the_queue_is(
    make_service: Any, job_watch: Any
) -> None:
    """The e-stop flag is set on the request's thread and the queue is cancelled on the
    e-stop thread after the devices are stopped; the running job may end in between.
    The job after it must not be started into the e-stop (it ended `failed`): the worker
    cancels it. Here only the flag is set, as in that window."""
    svc, client, watch = _service(make_service, job_watch)
    job = client.submit({"kind": "tie"})
    waiting = client.submit({"kind": "dock"})
    watch.wait_ties(job["job_id"], 1)
    svc.runner.engage_estop()
    rec = client.follow(job["job_id"], 10.0)
    assert rec["state"] == "failed" and rec["reason"] == "estop"
    w = client.follow(waiting["job_id"], 10.0)
    assert w["state"] == "cancelled" and w["reason"] == "estop", w
    svc.runner.stop_for_estop()


def test_estop_during_a_tie_aborts_the_tool(make_service: Any, job_watch: Any) -> None:
    svc, client, watch = _service(make_service, job_watch)
    tool = svc.cell.tool
    job = client.submit({"kind": "tie"})
    watch.wait_ties(job["job_id"], 1)
    # The next cycle runs until its timeout (5 s of sim time) unless the e-stop stops it,
    # so the e-stop surely lands mid-tie and a missed stop shows up as a `timeout`.
    tool.inject_hang()
    assert tool.cycle_running.wait(30.0), "the next tie never started"
    assert client.estop(True)["estop"]
    rec = client.follow(job["job_id"], 10.0)
    assert rec["state"] == "failed" and rec["reason"] == "estop"
    assert tool.stop_count >= 1 and tool.aborted_ties == 1
    assert tool.last_tie_status is TieStatus.ABORTED
    last = rec["results"]["intersections"][-1]
    assert last["tie"] == "aborted"
    # Stopped within a few control periods of the request, not at the cycle's end: the
    # aborted cycle ran well under the tool's timeout, in sim time.
    assert last["timings_s"]["tool_cycle_s"] < 0.6 * tool.config.tie_timeout_s, last
    assert _arm_is_still(svc)
    # Released: the tool is idle and ties again. The tool was among the bars when the
    # e-stop hit, so the next job first backs it out along its own axis, in a straight line.
    arm = svc.cell.arm
    q_stopped = np.asarray(arm.joint_state().q_rad, dtype=np.float64)
    base_T_tcp0 = svc.cell.robot.base_T_tcp(q_stopped)
    labels: list[str] = []
    ends: list[np.ndarray] = []
    execute = arm.execute

    def recording(traj: Any, *args: Any, **kw: Any) -> Any:
        labels.append(traj.label)
        ends.append(np.asarray(traj.q_rad[-1]))
        return execute(traj, *args, **kw)

    arm.execute = recording
    ties = tool.ties_done
    client.estop(False)
    again = client.follow(client.submit({"kind": "tie", "max_count": 1})["job_id"], 60.0)
    assert again["state"] == "done", again["reason"]
    assert tool.ties_done == ties + 1
    arm.execute = execute
    assert labels[0] == "recover-retract", labels[:3]
    # Where the retract ended: 0.10 m back along the tool z axis, same orientation.
    base_T_tcp1 = svc.cell.robot.base_T_tcp(ends[0])
    back = np.eye(4)
    back[2, 3] = -0.10
    np.testing.assert_allclose(base_T_tcp1, base_T_tcp0 @ back, atol=1e-4)


def test_protective_stop_mid_job_fails_with_reason(make_service: Any, job_watch: Any) -> None:
    svc, client, watch = _service(make_service, job_watch)
    job = client.submit({"kind": "tie"})
    watch.wait_ties(job["job_id"], 1)
    svc.cell.arm.inject_protective_stop(svc.cell.world.clock.now_s() + 0.5)
    rec = client.follow(job["job_id"], 30.0)
    assert rec["state"] == "failed"
    assert rec["reason"].startswith("protective_stop")
    assert svc.cell.arm.status().protective_stop
    assert _arm_is_still(svc)
    state = client.state()
    assert state["mode"] == "fault" and any("protective" in f for f in state["faults"])
    # A job now fails at once with the same reason; an e-stop cycle is the operator's reset.
    again = client.follow(client.submit({"kind": "tie", "max_count": 1})["job_id"], 30.0)
    assert again["state"] == "failed" and again["reason"].startswith("protective_stop")
    client.estop(True)
    client.estop(False)
    assert not svc.cell.arm.status().protective_stop and client.state()["mode"] == "idle"
    ok = client.follow(client.submit({"kind": "tie", "max_count": 1})["job_id"], 60.0)
    assert ok["state"] == "done", ok["reason"]


def test_tool_jam_mid_job_fails_with_reason(make_service: Any, job_watch: Any) -> None:
    svc, client, watch = _service(make_service, job_watch)
    job = client.submit({"kind": "tie"})
    watch.wait_ties(job["job_id"], 1)
    svc.cell.tool.inject_jam()
    rec = client.follow(job["job_id"], 30.0)
    assert rec["state"] == "failed" and rec["reason"].startswith("tool jam")
    jammed = [i for i in rec["results"]["intersections"] if i["tie"] == "jam"]
    assert len(jammed) == 1
    assert _arm_is_still(svc)
    assert any("jam" in f for f in client.state()["faults"])
    client.estop(True)
    client.estop(False)
    assert client.state()["faults"] == []


def test_arm_link_lost_mid_job(make_service: Any, job_watch: Any) -> None:
    svc, client, watch = _service(make_service, job_watch)
    job = client.submit({"kind": "tie"})
    watch.wait_ties(job["job_id"], 1)
    svc.cell.arm.inject_disconnect(after_samples=10)
    rec = client.follow(job["job_id"], 30.0)
    assert rec["state"] == "failed" and rec["reason"].startswith("connection_lost")
    assert client.alive()
    # The service keeps answering with the arm gone.
    assert json.dumps(client.state())


def test_a_job_whose_record_has_ended_does_not_read_the_cell_busy(
    make_service: Any, job_watch: Any
) -> None:
    """The worker publishes a job's end, then clears it as the current job: a client that
    saw the record end and asked for the cell state in between read it busy. Held in that
    gap (the ended job still current), the state is idle; a running job still reads busy."""
    svc, client, watch = _service(make_service, job_watch)
    job = client.submit({"kind": "tie", "max_count": 1})
    watch.wait_ties(job["job_id"], 1)
    assert client.state()["mode"] == "busy"
    rec = client.follow(job["job_id"], 60.0)
    assert rec["state"] == "done"
    runner = svc.runner
    with runner._lock:
        runner._current = job["job_id"]  # the gap: ended, not yet cleared
    try:
        state = client.state()
        assert state["mode"] == "idle" and state["job_id"] is None
    finally:
        with runner._lock:
            runner._current = None

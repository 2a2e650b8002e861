"""URArm fault handling against the UR controller emulator, with the real ur_rtde library.

No test reads the wall clock: faults fire on what the emulator received (`after_setpoints`,
`wait_setpoints`), boundedness shows in which layer's error ended a call (the pre-check's own
deadline, the stream's staleness check) and how many samples ran, and a hang fails through
pytest-timeout (`TEST_TIMEOUT_S`) rather than through an elapsed-time assertion.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterator

import numpy as np
import pytest
from tests_drivers_helpers import wait_until
from tests_drivers_ur import (
    HANG_S,
    TEST_TIMEOUT_S,
    fast_config,
    free_loopback_host,
    ur_arm,
    ursim,
)

from drivers.errors import (
    ConnectionLost,
    DeviceTimeout,
    LimitExceeded,
    NotConnected,
    ProtectiveStop,
)
from drivers.sim.ursim import URSimControl
from drivers.ur import URArm
from motion.types import JointTrajectory

pytestmark = pytest.mark.timeout(TEST_TIMEOUT_S)

PERIOD_S = 0.008


def ramp(q0: np.ndarray, dq: np.ndarray, n: int, period_s: float = PERIOD_S) -> JointTrajectory:
    s = np.linspace(0.0, 1.0, n)[:, None]
    q = q0[None, :] + s * dq[None, :]
    qd = np.repeat((dq / ((n - 1) * period_s))[None, :], n, axis=0)
    return JointTrajectory(q_rad=q, qd_rad_s=qd, period_s=period_s, label="ramp")


def test_protective_stop_mid_trajectory_stops_streaming_and_recovers() -> None:
    # The unlock delay makes clear_fault() retry, as a real controller needs for 5 s.
    with ur_arm(pstop_unlock_delay_s=0.3) as (arm, sim):
        q0 = arm.joint_state().q_rad
        sim.control.call("pstop", after_setpoints=40)
        with pytest.raises(ProtectiveStop) as info:
            arm.execute(ramp(q0, np.full(6, 0.3), 126))
        executed = info.value.executed
        assert not executed.completed and executed.reason == "protective_stop"
        assert 40 <= executed.n_sent <= 45
        np.testing.assert_allclose(
            executed.q_sent_rad, ramp(q0, np.full(6, 0.3), 126).q_rad[: executed.n_sent]
        )
        assert arm.status().protective_stop and arm.safety_mode() == "PROTECTIVE_STOP"
        # Streaming stopped: the controller saw no servoJ beyond what the driver reports, and
        # with its program stopped it takes no more; a second trajectory is refused before
        # anything is sent.
        state = sim.control.call("state")
        seen = int(state["commands_seen"]["11"])
        assert seen <= executed.n_sent + 1 and not state["program_running"]
        with pytest.raises(ProtectiveStop):
            arm.execute(ramp(arm.joint_state().q_rad, np.full(6, 0.1), 51))
        assert int(sim.control.call("state")["commands_seen"]["11"]) == seen
        arm.clear_fault()
        assert not arm.status().protective_stop and arm.safety_mode() == "NORMAL"
        res = arm.execute(ramp(arm.joint_state().q_rad, np.full(6, 0.1), 51))
        assert res.completed


def test_emulator_killed_mid_trajectory_raises_connection_lost() -> None:
    with ur_arm() as (arm, sim):
        q0 = arm.joint_state().q_rad
        sim.control.call("exit", after_setpoints=30)
        with pytest.raises(ConnectionLost) as info:
            arm.execute(ramp(q0, np.full(6, 0.2), 101))
        # Noticed within a couple of samples of the exit (not by the worker's budget).
        executed = info.value.executed
        assert 29 <= executed.n_sent <= 32 and executed.reason == "connection_lost"
        assert not arm.status().connected
        assert arm.stop() is False
        with pytest.raises(ConnectionLost):
            arm.joint_state()


def test_controller_outage_then_bounded_reconnect() -> None:
    # Attempts at 0, 0.2, 0.6 and 1.4 s: the later ones find the controller back.
    with ur_arm(reconnect_attempts=4, reconnect_backoff_s=0.2) as (arm, sim):
        q0 = arm.joint_state().q_rad
        # Links dropped and connections refused for a while (a controller reboot).
        sim.control.call("outage", after_setpoints=20, refuse_s=0.5)
        with pytest.raises(ConnectionLost) as info:
            arm.execute(ramp(q0, np.full(6, 0.2), 101))
        assert 19 <= info.value.executed.n_sent <= 22
        try:
            arm.reconnect()
        except ConnectionLost:
            print(sim.log_text())
            raise
        assert arm.is_connected
        res = arm.execute(ramp(arm.joint_state().q_rad, np.full(6, -0.1), 51))
        assert res.completed


def test_controller_that_stops_answering_mid_trajectory() -> None:
    with ur_arm() as (arm, sim):
        q0 = arm.joint_state().q_rad
        sim.control.call("silence", after_setpoints=30)
        # The stream's own staleness check ends it (not the worker's budget, which would
        # carry no executed result).
        with pytest.raises(DeviceTimeout, match="no controller data") as info:
            arm.execute(ramp(q0, np.full(6, 0.2), 101))
        # Silence is noticed once the data is stale_timeout_s (0.2 s = 25 samples) old.
        assert info.value.executed.reason == "timeout"
        assert 29 <= info.value.executed.n_sent <= 60
        assert not arm.status().connected
        assert arm.stop() is False
        # Closing must not hang on the silent link either (the emulator is still silent):
        # a hang here fails through the test's timeout.
        arm.close()
        assert not arm.is_connected


@pytest.fixture
def silent_host() -> Iterator[str]:
    """A host whose UR ports accept TCP connections and never say anything."""
    host = free_loopback_host()
    servers = []
    conns: list[socket.socket] = []
    for port in (29999, 30004):
        srv = socket.socket()
        srv.bind((host, port))
        srv.listen(4)
        servers.append(srv)

    def accept(srv: socket.socket) -> None:
        try:
            while True:
                conns.append(srv.accept()[0])
        except OSError:
            pass

    threads = [threading.Thread(target=accept, args=(s,), daemon=True) for s in servers]
    for th in threads:
        th.start()
    yield host
    for s in servers + conns:
        s.close()


def test_silent_host_fails_the_precheck_within_its_timeout(silent_host: str) -> None:
    arm = URArm(fast_config(silent_host, connect_timeout_s=0.3, reconnect_attempts=2))
    # The pre-check's own deadline ends it (ur_rtde alone would wait without limit; the
    # worker's connect budget would say "did not return" after many seconds).
    with pytest.raises(DeviceTimeout, match=r"dashboard at .*: no answer in time"):
        arm.connect()
    assert not arm.is_connected
    with pytest.raises(NotConnected):
        arm.joint_state()


def test_closed_ports_are_refused_quickly() -> None:
    arm = URArm(fast_config(free_loopback_host(), reconnect_attempts=2))
    with pytest.raises(ConnectionLost, match="refused"):
        arm.connect()
    assert not arm.is_connected


def test_slow_controller() -> None:
    with ursim() as sim:
        # Answers slower than the connect timeout: the pre-check gives up in time.
        sim.control.call("slow", reply_delay_s=0.8)
        arm = URArm(fast_config(sim.host, connect_timeout_s=0.3))
        with pytest.raises(DeviceTimeout, match=r"dashboard at .*: no answer in time"):
            arm.connect()
        # Data at 50 Hz instead of 500 Hz: slower, still fresh enough, still on target.
        sim.control.call("slow", reply_delay_s=0.0, data_period_s=0.02)
        arm = URArm(fast_config(sim.host))
        arm.connect()
        try:
            q0 = arm.joint_state().q_rad
            traj = ramp(q0, np.full(6, 0.1), 51)
            res = arm.execute(traj)
            assert res.completed
            np.testing.assert_allclose(arm.joint_state().q_rad, traj.q_rad[-1], atol=1e-9)
        finally:
            arm.close()


def test_stop_from_another_thread_ends_the_stream() -> None:
    with ur_arm() as (arm, sim):
        q0 = arm.joint_state().q_rad
        sim.control.call("clear_setpoints")

        def stop_after_20_setpoints() -> None:
            watcher = URSimControl(sim.host, int(sim.info["control_port"]))
            try:
                watcher.wait_setpoints(20, timeout_s=HANG_S)
            finally:
                watcher.close()
            arm.stop()

        stopper = threading.Thread(target=stop_after_20_setpoints)
        stopper.start()
        res = arm.execute(ramp(q0, np.full(6, 0.5), 1251))  # 10 s long
        stopper.join(timeout=HANG_S)
        assert not res.completed and res.reason == "stopped"
        # The stop came once the controller had 20 setpoints, all of which the driver sent.
        assert 20 <= res.n_sent < 1251
        assert wait_until(lambda: bool(np.all(arm.joint_state().qd_rad_s == 0.0)), HANG_S)


def test_trajectory_period_must_fit_the_controller_period() -> None:
    with ur_arm() as (arm, _sim):
        q0 = arm.joint_state().q_rad
        with pytest.raises(LimitExceeded, match="multiple"):
            arm.execute(ramp(q0, np.full(6, 0.01), 11, period_s=0.003))


def test_state_is_readable_while_a_trajectory_streams() -> None:
    with ur_arm() as (arm, sim):
        q0 = arm.joint_state().q_rad
        sim.control.call("clear_setpoints")
        results = []
        runner = threading.Thread(
            target=lambda: results.append(arm.execute(ramp(q0, np.full(6, 0.5), 1251)))
        )
        runner.start()
        try:
            sim.control.wait_setpoints(5, timeout_s=HANG_S)
            assert arm.status().executing
            # The state follows the arm while the (10 s) stream runs.
            assert wait_until(lambda: arm.joint_state().q_rad[0] > q0[0] + 0.01, HANG_S)
            assert arm.status().executing
        finally:
            arm.stop()
            runner.join(timeout=HANG_S)
        # stop() ended the stream: it was still running when the state was read.
        assert results and results[0].reason == "stopped"

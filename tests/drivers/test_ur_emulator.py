"""The real ur_rtde library against the UR controller emulator (drivers/sim/ursim/).

These use rtde_control / rtde_receive directly, in this process: that is safe only because
the emulator is a healthy separate process here (the driver itself isolates ur_rtde in a
worker process, see drivers/ur/).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from tests_drivers_helpers import wait_until
from tests_drivers_ur import HANG_S, HAVE_UR_RTDE, TEST_TIMEOUT_S, ursim

from drivers import registry
from drivers.errors import DriverConfigError
from drivers.sim.ursim import JointSim, URSimConfig, URSimProcess, variable_type
from drivers.ur import URArm, URArmConfig

pytestmark = [
    pytest.mark.skipif(not HAVE_UR_RTDE, reason="ur_rtde is not installed"),
    pytest.mark.timeout(TEST_TIMEOUT_S),
]


@pytest.fixture
def sim() -> Iterator[URSimProcess]:
    with ursim() as s:
        yield s


@pytest.fixture
def rtde(sim: URSimProcess) -> Iterator[tuple[Any, Any]]:
    import rtde_control
    import rtde_receive

    recv = rtde_receive.RTDEReceiveInterface(sim.host, 500.0)  # the library's full recipe
    ctrl = rtde_control.RTDEControlInterface(sim.host, 500.0)
    yield ctrl, recv
    ctrl.stopScript()
    # Disconnect while the emulator still runs: pytest keeps the objects alive past this
    # fixture, and a link that drops later would send ur_rtde into its own reconnects.
    ctrl.disconnect()
    recv.disconnect()


def test_library_connects_and_uploads_its_control_script(
    sim: URSimProcess, rtde: tuple[Any, Any]
) -> None:
    ctrl, recv = rtde
    assert ctrl.isConnected() and recv.isConnected() and ctrl.isProgramRunning()
    state = sim.control.call("state")
    assert state["program_running"] and state["scripts_received"] == 1
    assert recv.getRobotMode() == 7 and recv.getSafetyMode() == 1
    t0 = recv.getTimestamp()
    assert wait_until(lambda: recv.getTimestamp() > t0 + 0.05, HANG_S)


def test_movej_ends_at_the_target(rtde: tuple[Any, Any]) -> None:
    ctrl, recv = rtde
    target = np.asarray(recv.getActualQ()) + np.array([0.3, -0.2, 0.1, 0.0, 0.2, -0.3])
    assert ctrl.moveJ(target.tolist(), 1.0, 3.0)
    # moveJ returns when the script reports done; the receive interface may still hold the
    # data package of the last control step before standstill (seen: 3e-7 rad off).
    assert wait_until(
        lambda: (
            np.allclose(recv.getActualQ(), target, atol=1e-9)
            and max(abs(v) for v in recv.getActualQd()) == 0.0
        ),
        HANG_S,
    )
    np.testing.assert_allclose(recv.getActualQ(), target, atol=1e-9)


def test_streamed_servoj_setpoints_are_recorded_and_followed(
    sim: URSimProcess, rtde: tuple[Any, Any]
) -> None:
    ctrl, recv = rtde
    q0 = np.asarray(recv.getActualQ())
    sim.control.call("clear_setpoints")
    sent = [q0 + np.full(6, 0.002 * k) for k in range(1, 101)]
    for q in sent:
        t_cycle = ctrl.initPeriod()
        assert ctrl.servoJ(q.tolist(), 0.5, 0.5, 0.002, 0.1, 300)
        ctrl.waitPeriod(t_cycle)
    assert wait_until(lambda: np.allclose(recv.getActualQ(), sent[-1], atol=1e-12), HANG_S)
    ctrl.servoStop(4.0)
    recorded = np.asarray(sim.control.call("setpoints")["setpoints"])
    np.testing.assert_array_equal(recorded, np.asarray(sent))


def test_speedj_moves_and_speed_stop_halts(rtde: tuple[Any, Any]) -> None:
    ctrl, recv = rtde
    q0 = np.asarray(recv.getActualQ())
    assert ctrl.speedJ([0.2, 0.0, 0.0, 0.0, 0.0, -0.2], 2.0, 0.0)
    assert wait_until(lambda: recv.getActualQd()[0] > 0.19, HANG_S)
    ctrl.speedStop(4.0)
    assert wait_until(lambda: max(abs(v) for v in recv.getActualQd()) == 0.0, HANG_S)
    q1 = np.asarray(recv.getActualQ())
    assert q1[0] > q0[0] and q1[5] < q0[5] and q1[1] == q0[1]


def test_protective_stop_is_reported_and_unlocked_over_the_dashboard(
    sim: URSimProcess, rtde: tuple[Any, Any]
) -> None:
    import dashboard_client

    ctrl, recv = rtde
    sim.control.call("pstop")
    assert wait_until(lambda: bool(recv.isProtectiveStopped()), HANG_S)
    assert recv.getSafetyMode() == 3
    assert wait_until(lambda: not ctrl.isProgramRunning(), HANG_S)
    dash = dashboard_client.DashboardClient(sim.host)
    dash.connect()
    assert "PROTECTIVE_STOP" in dash.safetystatus()
    dash.closeSafetyPopup()
    dash.unlockProtectiveStop()
    assert wait_until(lambda: recv.getSafetyMode() == 1, HANG_S)
    assert dash.polyscopeVersion().startswith("5.11")
    dash.disconnect()
    ctrl.reuploadScript()
    assert wait_until(lambda: bool(ctrl.isProgramRunning()), HANG_S)


def test_driver_move_to_and_modes(sim: URSimProcess) -> None:
    arm = URArm(URArmConfig(host=sim.host, connect_timeout_s=1.0, speed_scaling=0.5))
    with arm:
        assert arm.robot_mode() == "RUNNING" and arm.safety_mode() == "NORMAL"
        target = arm.joint_state().q_rad + 0.2
        state = arm.move_to(target)
        np.testing.assert_allclose(state.q_rad, target, atol=1e-4)
        assert arm.status().connected and not arm.status().protective_stop


def test_registry_builds_the_ur_driver() -> None:
    arm = registry.create("arm", "ur_rtde", {"host": "127.0.0.1", "connect_timeout_s": 0.5})
    assert isinstance(arm, URArm) and arm.config.connect_timeout_s == 0.5
    with pytest.raises(DriverConfigError, match="30004"):
        URArmConfig(rtde_port=40004)
    with pytest.raises(DriverConfigError, match="speed_scaling"):
        URArmConfig(speed_scaling=1.5)


def test_emulator_types_and_joint_limits() -> None:
    assert variable_type("actual_q") == "VECTOR6D"
    assert variable_type("output_int_register_7") == "INT32"
    assert variable_type("no_such_thing") == "NOT_FOUND"
    joints = JointSim(URSimConfig())
    target = joints.q.copy()
    target[2] = 4.0  # beyond the elbow's +pi limit
    joints.movej(target, 3.0, 40.0)
    for _ in range(2000):
        joints.step(0.002)
        if joints.limit_hit:
            break
    assert joints.limit_hit and joints.q[2] <= np.pi and not joints.moving

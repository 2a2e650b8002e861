"""ArmDriver contract, run against SimArm (the ur_rtde driver adds itself to `arm`)."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import numpy as np
import pytest

from drivers.errors import ConnectionLost, LimitExceeded, NotConnected, ProtectiveStop
from drivers.interfaces import ArmDriver, ArmLimits
from drivers.sim.clock import HandOverClock
from drivers.sim.twins import SimArm, SimArmConfig
from drivers.sim.world import SimWorld
from motion.types import JointTrajectory

PERIOD_S = 0.008


def ramp(q0: np.ndarray, dq: np.ndarray, n: int, period_s: float = PERIOD_S) -> JointTrajectory:
    s = np.linspace(0.0, 1.0, n)[:, None]
    q = q0[None, :] + s * dq[None, :]
    qd = np.repeat((dq / ((n - 1) * period_s))[None, :], n, axis=0)
    return JointTrajectory(q_rad=q, qd_rad_s=qd, period_s=period_s, label="ramp")


@pytest.fixture(params=["sim", "ur", pytest.param("ur_hardware", marks=pytest.mark.hardware)])
def arm(request: pytest.FixtureRequest, world: SimWorld) -> Iterator[ArmDriver]:
    if request.param == "ur":  # URArm + the real ur_rtde library + the emulator process
        from tests_drivers_ur import ur_arm

        with ur_arm() as (ur, _sim):
            yield ur
        return
    if request.param == "ur_hardware":  # a real controller at $REBAR_UR_HOST
        from tests_drivers_ur import hardware_arm

        with hardware_arm() as ur:
            yield ur
        return
    drv = SimArm(SimArmConfig(), world)
    drv.connect()
    yield drv
    drv.close()


def test_state_before_connect_is_refused(world: SimWorld) -> None:
    with pytest.raises(NotConnected):
        SimArm(SimArmConfig(), world).joint_state()


def test_execute_streams_every_sample_and_ends_on_target(arm: ArmDriver) -> None:
    q0 = arm.joint_state().q_rad
    traj = ramp(q0, np.full(6, 0.2), 101)
    res = arm.execute(traj)
    assert res.completed and res.n_sent == traj.n_samples == res.n_planned
    np.testing.assert_allclose(res.q_sent_rad, traj.q_rad)
    assert np.all(np.diff(res.stamps_s) == pytest.approx(PERIOD_S))
    state = arm.joint_state()
    np.testing.assert_allclose(state.q_rad, traj.q_rad[-1], atol=1e-9)
    np.testing.assert_allclose(state.qd_rad_s, 0.0)


def test_trajectory_outside_joint_limits_is_refused_before_moving(world: SimWorld) -> None:
    limits = ArmLimits(q_min_rad=(-3.0,) * 6, q_max_rad=(3.0,) * 6)
    arm = SimArm(SimArmConfig(limits=limits), world)
    arm.connect()
    q0 = arm.joint_state().q_rad
    with pytest.raises(LimitExceeded, match="outside"):
        arm.execute(ramp(q0, np.array([0.0, 0.0, 0.0, 0.0, 0.0, 3.5]), 2001))
    np.testing.assert_allclose(arm.joint_state().q_rad, q0)


def test_too_fast_and_far_away_trajectories_are_refused(arm: ArmDriver) -> None:
    q0 = arm.joint_state().q_rad
    with pytest.raises(LimitExceeded):
        arm.execute(ramp(q0, np.full(6, 1.0), 11))  # 12.5 rad/s
    with pytest.raises(LimitExceeded, match="starts"):
        arm.execute(ramp(q0 + 0.5, np.full(6, 0.1), 101))
    with pytest.raises(LimitExceeded, match="joints"):
        arm.execute(ramp(q0[:5], np.full(5, 0.1), 101))


def test_protective_stop_mid_trajectory(world: SimWorld) -> None:
    arm = SimArm(SimArmConfig(), world)
    arm.connect()
    q0 = arm.joint_state().q_rad
    arm.inject_protective_stop(at_s=world.clock.now_s() + 0.4)
    with pytest.raises(ProtectiveStop) as info:
        arm.execute(ramp(q0, np.full(6, 0.3), 126))  # 1.0 s long
    executed = info.value.executed
    assert not executed.completed and 0 < executed.n_sent < 126
    assert arm.status().protective_stop
    with pytest.raises(ProtectiveStop):
        arm.execute(ramp(arm.joint_state().q_rad, np.full(6, 0.1), 51))
    arm.clear_fault()
    assert not arm.status().protective_stop
    assert arm.execute(ramp(arm.joint_state().q_rad, np.full(6, 0.1), 51)).completed


def test_disconnect_mid_trajectory_reports_what_ran(world: SimWorld) -> None:
    arm = SimArm(SimArmConfig(), world)
    arm.connect()
    q0 = arm.joint_state().q_rad
    arm.inject_disconnect(after_samples=30)
    with pytest.raises(ConnectionLost) as info:
        arm.execute(ramp(q0, np.full(6, 0.2), 101))
    assert info.value.executed.n_sent == 30
    assert not arm.status().connected
    assert arm.stop() is False


def test_latency_and_tracking_error(world: SimWorld) -> None:
    arm = SimArm(
        SimArmConfig(latency_s=5 * PERIOD_S, tracking_error_rad=1e-3),
        world,
        rng=np.random.default_rng(1),
    )
    arm.connect()
    q0 = arm.joint_state().q_rad
    traj = ramp(q0, np.full(6, 0.2), 101)
    res = arm.execute(traj)
    lag_err = res.q_measured_rad[5:] - traj.q_rad[:-5]
    assert np.abs(lag_err).max() < 6e-3  # 1 mrad noise, lagged by exactly 5 samples
    assert np.abs(res.q_measured_rad[5] - traj.q_rad[5]).max() > 1e-3
    np.testing.assert_allclose(arm.joint_state().q_rad, traj.q_rad[-1], atol=6e-3)


@pytest.mark.timeout(30)
def test_stop_from_another_thread_ends_the_motion() -> None:
    clock = HandOverClock(at_s=1.0)
    world = SimWorld(clock=clock)
    arm = SimArm(SimArmConfig(), world)
    arm.connect()
    q0 = arm.joint_state().q_rad

    def stop_at_one_second() -> None:
        if clock.reached.wait(5.0):
            arm.stop()
        clock.resume.set()

    stopper = threading.Thread(target=stop_at_one_second)
    stopper.start()
    res = arm.execute(ramp(q0, np.full(6, 0.5), 501))  # 4 s of sim time
    stopper.join(5.0)
    assert not res.completed and res.reason == "stopped"
    # Stopped 1 s (125 periods) into the motion, and the arm stands still.
    assert abs(res.n_sent - 125) <= 1
    assert res.stamps_s[-1] <= 1.0
    np.testing.assert_array_equal(arm.joint_state().qd_rad_s, np.zeros(6))


def test_a_stop_between_the_callers_check_and_execute_is_never_lost(arm: ArmDriver) -> None:
    """The e-stop window: the caller reads the generation, checks its own flags, and a stop
    lands before `execute()` is called. The arm must not move at all (issue 18 item 4)."""
    q0 = arm.joint_state().q_rad
    traj = ramp(q0, np.full(6, 0.2), 101)
    generation = arm.stop_generation
    arm.stop()  # lands after the caller's last check, before the command
    res = arm.execute(traj, stop_generation=generation)
    assert not res.completed and res.reason == "stopped"
    assert res.n_sent == 0
    np.testing.assert_allclose(arm.joint_state().q_rad, q0, atol=1e-9)
    # A later call that read the generation after the stop runs normally.
    res = arm.execute(traj, stop_generation=arm.stop_generation)
    assert res.completed and res.n_sent == traj.n_samples


def test_stop_generation_counts_every_stop(arm: ArmDriver) -> None:
    g0 = arm.stop_generation
    arm.stop()
    arm.stop()
    assert arm.stop_generation == g0 + 2

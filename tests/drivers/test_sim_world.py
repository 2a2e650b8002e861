"""Sim clock, world and the twins' physics: time scales, watchdog, drift, camera mounts."""

from __future__ import annotations

import math

import numpy as np
import pytest
from tests_drivers_helpers import look_forward_T, small_intrinsics

from drivers.errors import StaleFrame
from drivers.interfaces import BaseLimits
from drivers.sim.clock import SimClock
from drivers.sim.twins import (
    SimBase,
    SimBaseConfig,
    SimCamera,
    SimCameraConfig,
    UnicycleModel,
    UnicycleNoise,
    wall_render_fn,
)
from drivers.sim.world import SimWorld
from rebar_common.errors import ConfigError
from rebar_common.se3 import planar_T


class _FakeWall:
    """A wall clock that only moves when slept on, recording each sleep."""

    def __init__(self) -> None:
        self.t_s = 1000.0
        self.sleeps: list[float] = []

    def now(self) -> float:
        return self.t_s

    def sleep(self, duration_s: float) -> None:
        self.sleeps.append(duration_s)
        self.t_s += duration_s


@pytest.mark.timeout(5)  # a virtual sleep of 100 s returns at once
def test_virtual_clock_advances_only_on_sleep() -> None:
    wall = _FakeWall()
    clock = SimClock(time_scale=0.0, wall_clock=wall.now, wall_sleep=wall.sleep)
    clock.sleep_s(100.0)
    assert clock.now_s() == 100.0
    assert wall.sleeps == []  # never waits on the wall clock
    clock.sleep_until_s(50.0)  # in the past: no-op
    assert clock.now_s() == 100.0
    assert clock.wall_timeout_s(100.0) == 0.0


def test_scaled_clock_runs_faster_than_real_time() -> None:
    wall = _FakeWall()
    clock = SimClock(time_scale=50.0, start_s=2.0, wall_clock=wall.now, wall_sleep=wall.sleep)
    assert clock.now_s() == 2.0
    clock.sleep_s(1.0)
    assert wall.sleeps == [pytest.approx(0.02)]  # 1 s of sim time is 1/50 s of wall time
    assert clock.now_s() == pytest.approx(3.0)
    clock.sleep_until_s(4.0)
    assert wall.sleeps[-1] == pytest.approx(0.02)
    assert clock.wall_timeout_s(5.0) == pytest.approx(0.1)
    clock.advance_s(10.0)  # a no-op for a wall-clock-driven clock
    assert clock.now_s() == pytest.approx(4.0)


def test_bad_time_scale() -> None:
    with pytest.raises(ConfigError):
        SimClock(time_scale=-1.0)


def test_unicycle_respects_acceleration_limits() -> None:
    lim = BaseLimits(v_max_mps=1.0, omega_max_rad_s=1.0, accel_max_mps2=0.5, alpha_max_rad_s2=1.0)
    m = UnicycleModel(lim, watchdog_timeout_s=10.0, t0_s=0.0)
    m.command(1.0, 0.0, 0.0)
    m.advance_to(1.0)
    assert m.v_mps == pytest.approx(0.5, abs=1e-9)
    assert m.x_m == pytest.approx(0.25, abs=1e-3)  # 1/2 a t^2
    m.advance_to(3.0)
    assert m.v_mps == pytest.approx(1.0)


def test_unicycle_turns_in_a_circle() -> None:
    lim = BaseLimits(v_max_mps=1.0, omega_max_rad_s=1.0, accel_max_mps2=1e6, alpha_max_rad_s2=1e6)
    m = UnicycleModel(lim, watchdog_timeout_s=100.0, t0_s=0.0, step_s=0.001)
    m.command(0.5, 0.5, 0.0)  # radius 1 m
    m.advance_to(math.pi / 0.5)  # half a turn
    assert m.x_m == pytest.approx(0.0, abs=2e-3)
    assert m.y_m == pytest.approx(2.0, abs=2e-3)


def test_odometry_drifts_from_the_true_pose(world: SimWorld) -> None:
    noise = UnicycleNoise(v_scale_error=0.02, yaw_drift_rad_s=0.01, v_noise_mps=0.01)
    base = SimBase(SimBaseConfig(noise=noise, watchdog_timeout_s=1.0), world)
    with base:
        for _ in range(40):
            base.command_velocity(0.4, 0.0)
            world.clock.advance_s(0.25)
        odo = base.odometry()
    x_true = world.world_T_base[0, 3]
    assert x_true > 3.0
    assert abs(odo.x_m - x_true) > 0.01  # 2 % scale error over > 3 m
    assert abs(odo.yaw_rad) > 0.05  # yaw drift over 10 s


def test_sim_base_writes_the_true_pose_into_the_world(world: SimWorld) -> None:
    world.set_world_T_base(planar_T(1.0, 2.0, math.pi / 2))
    base = SimBase(SimBaseConfig(watchdog_timeout_s=5.0), world)
    with base:
        for _ in range(10):
            base.command_velocity(0.5, 0.0)
            world.clock.advance_s(0.2)
        world.sync()
    T = world.world_T_base
    assert T[0, 3] == pytest.approx(1.0, abs=1e-6)
    assert T[1, 3] > 2.5  # drove along world +y


def test_base_mounted_camera_sees_the_wall_get_closer(world: SimWorld) -> None:
    k = small_intrinsics()
    cam = SimCamera(
        SimCameraConfig(mount="base", mount_T_cam=tuple(map(tuple, look_forward_T()))),
        world,
        render_fn=wall_render_fn(k, wall_x_m=2.0),
    )
    base = SimBase(SimBaseConfig(watchdog_timeout_s=5.0), world)
    with cam, base:
        d0 = float(np.median(cam.read(max_age_s=0.1).depth_m))
        for _ in range(10):
            base.command_velocity(0.5, 0.0)
            world.clock.advance_s(0.1)
        d1 = float(np.median(cam.read(max_age_s=0.1).depth_m))
    assert d0 == pytest.approx(2.0, abs=1e-4)
    assert d0 - d1 == pytest.approx(world.world_T_base[0, 3], abs=1e-4)


def test_flange_mounted_camera_uses_the_injected_kinematics(world: SimWorld) -> None:
    seen: list[np.ndarray] = []

    def flange_pose(q: np.ndarray) -> np.ndarray:
        seen.append(q.copy())
        return look_forward_T(x_m=float(q[0]), z_m=1.0)

    def render(world_T_cam: np.ndarray, stamp_s: float):  # type: ignore[no-untyped-def]
        return wall_render_fn(small_intrinsics(), wall_x_m=3.0)(world_T_cam, stamp_s)

    cam = SimCamera(SimCameraConfig(mount="flange"), world, render, flange_pose_fn=flange_pose)
    with cam:
        q = world.arm_state.q_rad.copy()
        q[0] = 0.5
        world.set_arm_state(q, np.zeros(6), world.clock.now_s())
        world.clock.advance_s(0.1)
        frame = cam.read(max_age_s=0.1)
    assert seen and seen[-1][0] == 0.5
    assert float(np.median(frame.depth_m)) == pytest.approx(2.5, abs=1e-4)


def test_camera_frames_exist_at_the_frame_period(world: SimWorld) -> None:
    calls: list[float] = []
    k = small_intrinsics()
    inner = wall_render_fn(k)

    def render(world_T_cam: np.ndarray, stamp_s: float):  # type: ignore[no-untyped-def]
        calls.append(stamp_s)
        return inner(world_T_cam, stamp_s)

    cam = SimCamera(
        SimCameraConfig(mount="base", frame_period_s=0.1, latency_s=0.05),
        world,
        render,
        intrinsics=k,
    )
    with cam:
        world.clock.advance_s(1.0)
        a = cam.read(max_age_s=0.2)
        b = cam.read(max_age_s=0.2)
        assert a is b  # same period, same frame
        assert world.clock.now_s() - a.stamp_s >= 0.05
        with pytest.raises(StaleFrame, match="old"):
            cam.read(max_age_s=0.01, timeout_s=0.3)
    assert len(calls) == len(set(calls))  # one render per frame period, never twice

"""BaseDriver contract: run against SimBase and against SerialBase over its pty emulator."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import pytest
from tests_drivers_helpers import LIMITS, WATCHDOG_S, BaseHarness, wait_until

from drivers.errors import ConnectionLost, DeviceFault, LimitExceeded, NotConnected
from drivers.interfaces import BaseLimits


def test_command_before_connect_is_refused(
    base_factory: Callable[[BaseLimits], BaseHarness],
) -> None:
    h = base_factory(LIMITS)
    with pytest.raises(NotConnected):
        h.driver.command_velocity(0.1, 0.0)


def test_context_manager_connects_and_closes(
    base_factory: Callable[[BaseLimits], BaseHarness],
) -> None:
    h = base_factory(LIMITS)
    with h.driver as drv:
        assert drv.is_connected
        assert drv.watchdog_timeout_s == pytest.approx(WATCHDOG_S)
    assert not h.driver.is_connected
    h.driver.close()  # idempotent


def test_command_returns_what_was_sent(base: BaseHarness) -> None:
    cmd = base.driver.command_velocity(0.2, -0.3)
    assert cmd.v_mps == pytest.approx(0.2, abs=1e-6)
    assert cmd.omega_rad_s == pytest.approx(-0.3, abs=1e-6)
    assert not cmd.clamped


def test_base_moves_forward_in_odometry(base: BaseHarness) -> None:
    odo0 = base.driver.odometry()
    for _ in range(5):
        base.driver.command_velocity(0.3, 0.0)
        base.advance(0.05)
    odo1 = base.driver.odometry()
    assert odo1.x_m > odo0.x_m + 0.01
    assert abs(odo1.y_m - odo0.y_m) < 0.01
    assert odo1.odom_T_base.shape == (4, 4)


def test_limits_clamp_and_log(base: BaseHarness, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        cmd = base.driver.command_velocity(5.0, -9.0)
    assert cmd.v_mps == pytest.approx(LIMITS.v_max_mps, abs=1e-6)
    assert cmd.omega_rad_s == pytest.approx(-LIMITS.omega_max_rad_s, abs=1e-6)
    assert cmd.clamped
    assert cmd.requested_v_mps == 5.0
    assert any("exceeds the limit" in r.message for r in caplog.records)


def test_strict_limits_raise(base_factory: Callable[[BaseLimits], BaseHarness]) -> None:
    h = base_factory(BaseLimits(v_max_mps=0.5, omega_max_rad_s=1.0, strict=True))
    h.driver.connect()
    with pytest.raises(LimitExceeded):
        h.driver.command_velocity(0.8, 0.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_commands_are_refused(base: BaseHarness, bad: float) -> None:
    with pytest.raises(LimitExceeded):
        base.driver.command_velocity(bad, 0.0)
    with pytest.raises(LimitExceeded):
        base.driver.command_velocity(0.0, bad)


def test_stop_confirms_and_base_comes_to_rest(base: BaseHarness) -> None:
    base.driver.command_velocity(0.3, 0.2)
    base.advance(0.05)
    assert base.driver.stop() is True
    base.advance(0.3)
    st = base.driver.status()
    assert abs(st.v_mps) < 1e-6 and abs(st.omega_rad_s) < 1e-6


def test_watchdog_stops_the_base_when_commands_stop(base: BaseHarness) -> None:
    base.driver.command_velocity(0.3, 0.0)
    base.advance(WATCHDOG_S + 0.3)
    st = base.driver.status()
    assert st.watchdog_tripped
    assert "watchdog" in st.faults
    assert abs(st.v_mps) < 1e-6
    x0 = base.driver.odometry().x_m
    base.advance(0.1)
    assert base.driver.odometry().x_m == pytest.approx(x0, abs=1e-6)
    # The next command re-arms the watchdog.
    base.driver.command_velocity(0.1, 0.0)
    assert not base.driver.status().watchdog_tripped


def test_estop_is_a_typed_fault_until_cleared(base: BaseHarness) -> None:
    base.estop()
    with pytest.raises(DeviceFault):
        base.driver.command_velocity(0.1, 0.0)
    base.driver.clear_faults()
    assert base.driver.command_velocity(0.1, 0.0).v_mps == pytest.approx(0.1, abs=1e-6)


@pytest.mark.timeout(10)
def test_disconnect_mid_motion_is_typed_and_stop_does_not_hang(base: BaseHarness) -> None:
    base.driver.command_velocity(0.3, 0.0)
    base.disconnect()
    with pytest.raises(ConnectionLost):
        base.driver.command_velocity(0.3, 0.0)
    assert base.driver.stop() is False
    base.driver.close()
    assert not base.driver.is_connected


def test_helpers_wait_until_is_bounded() -> None:
    assert wait_until(lambda: True, 0.1)
    assert not wait_until(lambda: False, 0.05)


def test_a_stop_between_the_callers_check_and_a_velocity_command_wins(base: BaseHarness) -> None:
    """The servo loop reads the generation, an e-stop stops the base, then the loop's next
    command goes out: it must go out as zero, and say so (issue 18 item 4)."""
    generation = base.driver.stop_generation
    assert base.driver.stop()
    cmd = base.driver.command_velocity(0.3, 0.2, stop_generation=generation)
    assert cmd.v_mps == 0.0 and cmd.omega_rad_s == 0.0 and cmd.clamped
    assert cmd.requested_v_mps == pytest.approx(0.3)
    base.advance(0.2)
    odo = base.driver.odometry()
    assert abs(odo.v_mps) < 1e-6 and abs(odo.omega_rad_s) < 1e-6
    cmd = base.driver.command_velocity(0.2, 0.0, stop_generation=base.driver.stop_generation)
    assert cmd.v_mps == pytest.approx(0.2, abs=1e-6)

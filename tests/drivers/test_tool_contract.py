"""TyingTool contract: run against SimTool and against SerialTool over its pty emulator."""

from __future__ import annotations

import time

import pytest
from tests_drivers_helpers import ToolHarness

from drivers.errors import ConnectionLost, DeviceTimeout
from drivers.interfaces import TieStatus


def test_tie_ok_reports_cycle_time(tool: ToolHarness) -> None:
    before = tool.driver.status().ties_done
    result = tool.driver.tie()
    assert result.status is TieStatus.OK and result.ok
    assert result.cycle_time_s > 0
    st = tool.driver.status()
    assert st.ties_done == before + 1
    assert st.ready and not st.busy and st.wire_ok and st.fault is None


def test_jam_is_a_result_and_latches_until_cleared(tool: ToolHarness) -> None:
    tool.inject_jam()
    assert tool.driver.tie().status is TieStatus.JAM
    assert tool.driver.status().fault == "jam"
    # The jam is still there: the tool refuses to tie, and says why.
    assert tool.driver.tie().status is TieStatus.JAM
    tool.driver.clear_fault()
    assert tool.driver.status().fault is None
    assert tool.driver.tie().ok


def test_no_wire_is_a_result_and_needs_a_reload(tool: ToolHarness) -> None:
    tool.inject_no_wire()
    assert tool.driver.tie().status is TieStatus.NO_WIRE
    st = tool.driver.status()
    assert st.fault == "no_wire" and not st.wire_ok
    tool.driver.clear_fault()
    assert tool.driver.tie().status is TieStatus.NO_WIRE
    tool.reload_wire()
    assert tool.driver.tie().ok


def test_a_cycle_that_never_ends_is_a_timeout_result(tool: ToolHarness) -> None:
    tool.inject_hang()
    t0 = time.monotonic()
    result = tool.driver.tie(timeout_s=0.3)
    assert result.status is TieStatus.TIMEOUT
    assert time.monotonic() - t0 < 2.0
    tool.driver.clear_fault()
    assert tool.driver.tie().ok


def test_disconnect_is_typed_and_does_not_hang(tool: ToolHarness) -> None:
    tool.disconnect()
    t0 = time.monotonic()
    with pytest.raises((ConnectionLost, DeviceTimeout)):
        tool.driver.tie()
    assert time.monotonic() - t0 < 2.0
    tool.driver.close()
    assert not tool.driver.is_connected

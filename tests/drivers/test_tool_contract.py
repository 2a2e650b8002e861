"""TyingTool contract: run against SimTool and against SerialTool over its pty emulator."""

from __future__ import annotations

import threading
import time

import pytest
from tests_drivers_helpers import ToolHarness

from drivers.errors import ConnectionLost, DeviceTimeout
from drivers.interfaces import TieResult, TieStatus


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


def _wait_busy(tool: ToolHarness, timeout_s: float = 2.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not tool.driver.status().busy:
        assert time.monotonic() < deadline, "the tie never started"
        time.sleep(0.005)


def _tie_in_thread(tool: ToolHarness, timeout_s: float) -> tuple[threading.Thread, list[TieResult]]:
    results: list[TieResult] = []
    t = threading.Thread(target=lambda: results.append(tool.driver.tie(timeout_s=timeout_s)))
    t.start()
    return t, results


def test_stop_while_idle_is_a_confirmed_no_op(tool: ToolHarness) -> None:
    before = tool.driver.status().ties_done
    t0 = time.monotonic()
    assert tool.driver.stop() is True
    assert time.monotonic() - t0 < 1.0
    st = tool.driver.status()
    assert st.ready and not st.busy and st.fault is None and st.ties_done == before
    # An earlier stop does not abort a later tie.
    assert tool.driver.tie().ok


def test_stop_aborts_a_tie_running_in_another_thread(tool: ToolHarness) -> None:
    # A cycle that would never end by itself: only the stop can end it before the timeout.
    tool.inject_hang()
    before = tool.driver.status().ties_done
    thread, results = _tie_in_thread(tool, timeout_s=20.0)
    try:
        _wait_busy(tool)
        t_stop = time.monotonic()
        assert tool.driver.stop() is True
        thread.join(1.0)
        assert not thread.is_alive(), "tie() did not return after stop()"
        assert time.monotonic() - t_stop < 0.5
    finally:
        if thread.is_alive():
            tool.driver.clear_fault()
            thread.join(5.0)
    assert [r.status for r in results] == [TieStatus.ABORTED]
    assert not results[0].ok
    # Not left mid-cycle, nothing latched, the aborted cycle is not counted.
    st = tool.driver.status()
    assert st.ready and not st.busy and st.fault is None and st.ties_done == before


def test_a_tie_after_stop_works(tool: ToolHarness) -> None:
    tool.inject_hang()  # keeps the first tie running until the stop, however slow the host
    thread, results = _tie_in_thread(tool, timeout_s=20.0)
    _wait_busy(tool)
    assert tool.driver.stop()
    thread.join(2.0)
    assert not thread.is_alive() and results[0].status is TieStatus.ABORTED
    before = tool.driver.status().ties_done
    result = tool.driver.tie()
    assert result.ok, result
    assert tool.driver.status().ties_done == before + 1


def test_stop_on_a_lost_link_returns_false_without_raising(tool: ToolHarness) -> None:
    tool.disconnect()
    t0 = time.monotonic()
    assert tool.driver.stop() is False
    assert time.monotonic() - t0 < 2.0

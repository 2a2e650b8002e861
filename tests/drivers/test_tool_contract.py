"""TyingTool contract: run against SimTool and against SerialTool over its pty emulator.

No wall-clock assertions: a call that could hang is bounded by `pytest.mark.timeout`, and a
test that stops a running tie waits on the device's `cycle_running` event and checks its
abort counter.
"""

from __future__ import annotations

import threading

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


@pytest.mark.timeout(10)
def test_a_cycle_that_never_ends_is_a_timeout_result(tool: ToolHarness) -> None:
    tool.inject_hang()
    result = tool.driver.tie(timeout_s=0.3)
    assert result.status is TieStatus.TIMEOUT
    tool.driver.clear_fault()
    assert tool.driver.tie().ok


@pytest.mark.timeout(10)
def test_disconnect_is_typed_and_does_not_hang(tool: ToolHarness) -> None:
    tool.disconnect()
    with pytest.raises((ConnectionLost, DeviceTimeout)):
        tool.driver.tie()
    tool.driver.close()
    assert not tool.driver.is_connected


def _wait_busy(tool: ToolHarness, timeout_s: float = 5.0) -> None:
    assert tool.cycle_running.wait(timeout_s), "the tie never started"


def _tie_in_thread(tool: ToolHarness, timeout_s: float) -> tuple[threading.Thread, list[TieResult]]:
    results: list[TieResult] = []
    t = threading.Thread(target=lambda: results.append(tool.driver.tie(timeout_s=timeout_s)))
    t.start()
    return t, results


@pytest.mark.timeout(10)
def test_stop_while_idle_is_a_confirmed_no_op(tool: ToolHarness) -> None:
    before = tool.driver.status().ties_done
    assert tool.driver.stop() is True
    st = tool.driver.status()
    assert st.ready and not st.busy and st.fault is None and st.ties_done == before
    assert tool.aborts() == 0
    # An earlier stop does not abort a later tie.
    assert tool.driver.tie().ok


@pytest.mark.timeout(30)
def test_stop_aborts_a_tie_running_in_another_thread(tool: ToolHarness) -> None:
    # A cycle that would never end by itself: only the stop can end it before the timeout
    # (20 s, longer than the join below).
    tool.inject_hang()
    before = tool.driver.status().ties_done
    thread, results = _tie_in_thread(tool, timeout_s=20.0)
    try:
        _wait_busy(tool)
        assert tool.driver.stop() is True
        thread.join(5.0)
        assert not thread.is_alive(), "tie() did not return after stop()"
    finally:
        if thread.is_alive():
            tool.driver.clear_fault()
            thread.join(5.0)
    assert [r.status for r in results] == [TieStatus.ABORTED]
    assert not results[0].ok
    assert tool.aborts() == 1  # the device's cycle was stopped, not just the host's wait
    # Not left mid-cycle, nothing latched, the aborted cycle is not counted.
    st = tool.driver.status()
    assert st.ready and not st.busy and st.fault is None and st.ties_done == before


@pytest.mark.timeout(30)
def test_a_tie_after_stop_works(tool: ToolHarness) -> None:
    tool.inject_hang()  # keeps the first tie running until the stop, however slow the host
    thread, results = _tie_in_thread(tool, timeout_s=20.0)
    _wait_busy(tool)
    assert tool.driver.stop()
    thread.join(5.0)
    assert not thread.is_alive() and results[0].status is TieStatus.ABORTED
    assert tool.aborts() == 1
    before = tool.driver.status().ties_done
    result = tool.driver.tie()
    assert result.ok, result
    assert tool.driver.status().ties_done == before + 1


@pytest.mark.timeout(10)
def test_stop_on_a_lost_link_returns_false_without_raising(tool: ToolHarness) -> None:
    tool.disconnect()
    assert tool.driver.stop() is False


@pytest.mark.timeout(10)
def test_a_stop_between_the_callers_check_and_tie_never_triggers(tool: ToolHarness) -> None:
    """A stop after the caller read the generation (e.g. during the journal write before the
    trigger) wins: the tool is never triggered and nothing is tied (issue 18 item 4)."""
    before = tool.driver.status().ties_done
    generation = tool.driver.stop_generation
    assert tool.driver.stop()
    result = tool.driver.tie(stop_generation=generation)
    assert result.status is TieStatus.ABORTED
    assert result.cycle_time_s == 0.0
    st = tool.driver.status()
    assert st.ties_done == before and st.ready and not st.busy
    # Read afresh, the next tie works.
    assert tool.driver.tie(stop_generation=tool.driver.stop_generation).ok
    assert tool.driver.status().ties_done == before + 1

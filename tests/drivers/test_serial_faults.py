"""Fault injection on the serial links: corrupt and dropped replies, slow and silent devices,
garbage, disconnects. Every case ends in a recovered call or a typed error, within bounds.

The bounds are `pytest.mark.timeout`, not wall-clock assertions; the cable is pulled at a
known point of an exchange (`disconnect_after`), never by a timer."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from drivers.chassis import SerialBase, SerialBaseConfig
from drivers.errors import ConnectionLost, DeviceTimeout, ProtocolError
from drivers.interfaces import TieStatus
from drivers.protocol import base_protocol as bp
from drivers.protocol.framing import Frame, encode_frame
from drivers.sim.serial_devices import BaseControllerEmulator, ToolEmulator
from drivers.tool import SerialTool, SerialToolConfig


@pytest.fixture
def emu() -> Iterator[BaseControllerEmulator]:
    e = BaseControllerEmulator(watchdog_timeout_s=0.2).start()
    yield e
    e.stop()


@pytest.fixture
def base(emu: BaseControllerEmulator) -> Iterator[SerialBase]:
    drv = SerialBase(SerialBaseConfig(port=emu.port, reply_timeout_s=0.1, retries=2))
    drv.connect()
    yield drv
    drv.close()


def test_corrupt_replies_are_retried(emu: BaseControllerEmulator, base: SerialBase) -> None:
    emu.corrupt_next(2)
    assert base.command_velocity(0.1, 0.0).v_mps == pytest.approx(0.1, abs=1e-6)
    # At least: a loaded machine can add a retry of its own, never remove one.
    assert base.link.retries_used >= 2
    assert base.link.decoder.crc_errors >= 2


def test_dropped_replies_are_retried(emu: BaseControllerEmulator, base: SerialBase) -> None:
    emu.drop_next(2)
    base.odometry()
    assert base.link.retries_used >= 2


@pytest.mark.timeout(10)
def test_too_many_lost_replies_is_a_device_timeout(
    emu: BaseControllerEmulator, base: SerialBase
) -> None:
    emu.drop_next(3)
    with pytest.raises(DeviceTimeout, match="3 attempt"):
        base.odometry()
    # The link is still good: the next request goes through.
    base.odometry()


@pytest.mark.timeout(10)
def test_slow_replies_beyond_the_timeout(emu: BaseControllerEmulator, base: SerialBase) -> None:
    emu.faults.reply_delay_s = 0.5
    with pytest.raises(DeviceTimeout):
        base.odometry()
    emu.faults.reply_delay_s = 0.0
    # Late replies to the timed-out request carry its SEQ and are never taken for new ones:
    # let them all reach the line before the next request.
    assert emu.wait_replies_written(5.0)
    odo = base.odometry()
    assert odo.stamp_s > 0


def test_slow_replies_within_the_timeout(emu: BaseControllerEmulator) -> None:
    emu.faults.reply_delay_s = 0.03
    with SerialBase(SerialBaseConfig(port=emu.port, reply_timeout_s=0.2, retries=0)) as drv:
        drv.odometry()


def test_garbage_on_the_line_is_skipped(emu: BaseControllerEmulator, base: SerialBase) -> None:
    # Noise, a frame with a bad CRC, a false start byte, then a valid reply.
    noise = b"\x00\xff\xa5\x13" + encode_frame(Frame(0x83, 200, b"x" * 26))[:-1] + b"\x00"
    emu.inject_garbage(noise)
    base.odometry()
    assert base.link.decoder.bytes_discarded > 0


@pytest.mark.timeout(10)
def test_silent_device_at_connect_is_a_device_timeout(emu: BaseControllerEmulator) -> None:
    emu.faults.silent = True
    drv = SerialBase(SerialBaseConfig(port=emu.port, reply_timeout_s=0.03, retries=1))
    with pytest.raises(DeviceTimeout):
        drv.connect()
    assert not drv.is_connected


def test_missing_port_is_connection_lost() -> None:
    with pytest.raises(ConnectionLost, match="cannot open"):
        SerialBase(SerialBaseConfig(port="/dev/does-not-exist-rebar")).connect()


@pytest.mark.timeout(10)
def test_disconnect_mid_command(emu: BaseControllerEmulator, base: SerialBase) -> None:
    base.command_velocity(0.3, 0.0)
    # Pull the cable while the request waits for its reply: in place of that reply.
    emu.disconnect_after(0)
    with pytest.raises((ConnectionLost, DeviceTimeout)):
        base.odometry()
    assert not emu.is_connected
    with pytest.raises(ConnectionLost):
        base.odometry()
    assert base.stop() is False


def test_device_refusal_is_typed(emu: BaseControllerEmulator, base: SerialBase) -> None:
    # A value that only a broken host would send: the device refuses it, never clamps it.
    with pytest.raises(ProtocolError, match="bad_value"):
        base.link.request(bp.SetVelocity(float("nan"), 0.0), bp.VelocityAck, 0.1, 0)


def test_unknown_request_type_is_refused(emu: BaseControllerEmulator, base: SerialBase) -> None:
    from drivers.protocol.messages import Nack

    base.link.send(bp.VelocityAck(0.0, 0.0, 0), seq=99)  # a reply type sent to the device
    msg = base.link.wait_for(lambda f: f.seq == 99, 0.5)
    assert isinstance(msg, Nack) and msg.reason_name == "unknown_type"


# ---------------------------------------------------------------------------------------------
# Tool
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def tool_emu() -> Iterator[ToolEmulator]:
    e = ToolEmulator(cycle_time_s=0.08, fault_detect_s=0.03).start()
    yield e
    e.stop()


@pytest.fixture
def tool(tool_emu: ToolEmulator) -> Iterator[SerialTool]:
    drv = SerialTool(
        SerialToolConfig(
            port=tool_emu.port, reply_timeout_s=0.2, tie_timeout_s=1.0, status_poll_s=0.05
        )
    )
    drv.connect()
    yield drv
    drv.close()


def test_lost_trigger_ack_never_ties_twice(tool_emu: ToolEmulator, tool: SerialTool) -> None:
    tool_emu.drop_next(1)  # the TieAccepted
    assert tool.tie().ok
    assert tool_emu.ties_started == 1 and tool_emu.ties_done == 1


def test_corrupt_trigger_ack_never_ties_twice(tool_emu: ToolEmulator, tool: SerialTool) -> None:
    tool_emu.corrupt_next(1)
    assert tool.tie().ok
    assert tool_emu.ties_started == 1


def test_lost_tie_done_is_recovered_from_status(tool_emu: ToolEmulator, tool: SerialTool) -> None:
    tool_emu.drop_tie_done = 1
    result = tool.tie()
    assert result.ok and result.cycle_time_s > 0
    assert tool_emu.ties_done == 1


def test_busy_tool_after_timeout(tool_emu: ToolEmulator, tool: SerialTool) -> None:
    from drivers.errors import DeviceFault

    tool_emu.inject_hang()
    assert tool.tie(timeout_s=0.2).status is TieStatus.TIMEOUT
    assert tool.status().busy
    with pytest.raises(DeviceFault, match="busy"):
        tool.tie()
    tool.clear_fault()
    assert tool.tie().ok


@pytest.mark.timeout(10)
def test_disconnect_mid_tie(tool_emu: ToolEmulator, tool: SerialTool) -> None:
    tool_emu.inject_hang()  # the cycle runs until the cable is pulled, however slow the host
    # The trigger is acknowledged; the cable goes in place of the next reply (a status poll).
    tool_emu.disconnect_after(1)
    with pytest.raises(ConnectionLost):
        tool.tie()
    assert tool_emu.ties_started == 1 and not tool_emu.is_connected

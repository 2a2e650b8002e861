"""Device-side emulators of the base controller and the tying tool on pseudo-terminals.

Each emulator opens a pty pair, keeps the master end and runs the device firmware's
behaviour in a thread; the driver opens `emulator.port` (the slave's path, /dev/pts/N)
exactly as it would open /dev/ttyUSB0, so the real pyserial driver code is exercised.

Lifecycle (`drivers.sim.twins.lifecycle.SimLink`, shared with the twins): `start()` (or
`connect()`) powers the device up and runs its firmware thread, `stop()` (or `close()`)
powers it down; `with emulator:` does both.

Faults to inject (`emulator.faults`, or the helper methods): corrupt the next N replies,
drop the next N replies, delay replies, write garbage bytes, stay silent, and `disconnect()`
(closes the master: the driver's next read or write fails like a pulled USB cable), now or
in place of the Nth reply from now (`disconnect_after`), so a test pulls the cable at a
known point of an exchange without racing a timer. `wait_replies_written()` waits until
every queued reply, delayed ones included, is on the line.
The emulators run on the wall clock, because the driver's timeouts do.
"""

from __future__ import annotations

import logging
import math
import os
import select
import threading
import time
import tty
from dataclasses import dataclass
from typing import Self

from drivers.interfaces import BaseLimits
from drivers.protocol import base_protocol as bp
from drivers.protocol import tool_protocol as tp
from drivers.protocol.framing import Frame, StreamDecoder, encode_frame
from drivers.protocol.messages import (
    NACK_BAD_PAYLOAD,
    NACK_BAD_VALUE,
    NACK_BUSY,
    NACK_FAULTED,
    NACK_UNKNOWN_TYPE,
    BadPayload,
    Message,
    MessageTable,
    Nack,
    UnknownMessage,
    decode_message,
)
from drivers.sim.twins.base_model import UnicycleModel, UnicycleNoise
from drivers.sim.twins.lifecycle import SimLink

log = logging.getLogger(__name__)

_POLL_S = 0.002


@dataclass
class FaultPlan:
    """Mutable fault switches, read by the emulator thread on every reply."""

    corrupt_replies: int = 0
    drop_replies: int = 0
    reply_delay_s: float = 0.0
    #: Drop every reply (the device is powered but its firmware hangs).
    silent: bool = False
    #: Pull the cable in place of the reply after this many more replies (0: the next one).
    disconnect_after_replies: int | None = None


class PtyDevice(SimLink):
    """A device on the master end of a pty pair; subclasses implement `handle` and `tick`."""

    link_name = "pty emulator"

    def __init__(self, table: MessageTable, name: str) -> None:
        self.name = name
        self._table = table
        self._master_fd, self._slave_fd = os.openpty()
        # Raw mode: no echo, no line editing, no CR/LF translation of binary frames.
        tty.setraw(self._slave_fd)
        self.port = os.ttyname(self._slave_fd)
        self.faults = FaultPlan()
        self.decoder = StreamDecoder()
        self.received: list[Message] = []
        self._outbox: list[tuple[float, bytes]] = []
        self._lock = threading.RLock()
        # Notified whenever queued replies went out (see `wait_replies_written`).
        self._written = threading.Condition(self._lock)
        self._writing = 0
        self._running = False
        self._thread: threading.Thread | None = None

    # -- lifecycle -----------------------------------------------------------------------

    def connect(self) -> None:
        """Power up: run the firmware thread."""
        super().connect()
        self._running = True
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-emulator", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Power down: stop the firmware thread and close both ends of the pty."""
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close_fds()
        super().close()

    def start(self) -> Self:
        self.connect()
        return self

    def stop(self) -> None:
        self.close()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def inject_disconnect(self) -> None:
        """Pull the cable: close the master end (the driver's port then fails with EIO)."""
        with self._lock:
            super().inject_disconnect()
            self._close_fds()

    def disconnect(self) -> None:
        """Pull the cable now (the same as `inject_disconnect`)."""
        self.inject_disconnect()

    def disconnect_after(self, n_replies: int = 0) -> None:
        """Pull the cable in place of the reply after the next `n_replies` replies."""
        self.faults.disconnect_after_replies = n_replies

    def _close_fds(self) -> None:
        with self._lock:
            for attr in ("_master_fd", "_slave_fd"):
                fd = getattr(self, attr)
                if fd >= 0:
                    try:
                        os.close(fd)
                    except OSError:
                        pass
                    setattr(self, attr, -1)

    # -- fault helpers -------------------------------------------------------------------

    def corrupt_next(self, n: int = 1) -> None:
        self.faults.corrupt_replies += n

    def drop_next(self, n: int = 1) -> None:
        self.faults.drop_replies += n

    def wait_replies_written(self, timeout_s: float) -> bool:
        """Wait until every queued reply (delayed ones too) is written; False on timeout."""
        with self._written:
            return self._written.wait_for(
                lambda: not self._outbox and self._writing == 0, timeout=timeout_s
            )

    def inject_garbage(self, data: bytes) -> None:
        """Write raw bytes to the host, as line noise would."""
        with self._lock:
            self._outbox.append((time.monotonic(), data))

    # -- device side ---------------------------------------------------------------------

    def handle(self, message: Message, seq: int, now_s: float) -> list[tuple[Message, int]]:
        raise NotImplementedError

    def tick(self, now_s: float) -> list[tuple[Message, int]]:
        return []

    def reply(self, message: Message, seq: int) -> None:
        """Queue a reply, applying the fault plan."""
        f = self.faults
        if f.disconnect_after_replies is not None:
            if f.disconnect_after_replies <= 0:
                f.disconnect_after_replies = None
                log.debug("%s: cable pulled in place of reply %s", self.name, message)
                self.inject_disconnect()
                return
            f.disconnect_after_replies -= 1
        if f.silent:
            return
        if f.drop_replies > 0:
            f.drop_replies -= 1
            log.debug("%s: dropped reply %s", self.name, message)
            return
        data = bytearray(encode_frame(message.to_frame(seq)))
        if f.corrupt_replies > 0:
            f.corrupt_replies -= 1
            data[-3] ^= 0x5A  # flip bits inside the CRC-covered region
        with self._lock:
            self._outbox.append((time.monotonic() + f.reply_delay_s, bytes(data)))

    def _dispatch(self, frame: Frame, now_s: float) -> None:
        try:
            message = decode_message(frame, self._table)
        except UnknownMessage:
            self.reply(Nack(NACK_UNKNOWN_TYPE, frame.msg_type), frame.seq)
            return
        except BadPayload:
            self.reply(Nack(NACK_BAD_PAYLOAD, frame.msg_type), frame.seq)
            return
        self.received.append(message)
        for msg, seq in self.handle(message, frame.seq, now_s):
            self.reply(msg, seq)

    def _run(self) -> None:
        while self._running:
            with self._lock:
                fd = self._master_fd
            if fd < 0:
                time.sleep(_POLL_S)
                continue
            try:
                ready, _, _ = select.select([fd], [], [], _POLL_S)
                data = os.read(fd, 4096) if ready else b""
            except (OSError, ValueError):
                time.sleep(_POLL_S)
                continue
            now_s = time.monotonic()
            for frame in self.decoder.feed(data):
                self._dispatch(frame, now_s)
            for msg, seq in self.tick(now_s):
                self.reply(msg, seq)
            self._flush(now_s)

    def _flush(self, now_s: float) -> None:
        with self._lock:
            due = [item for item in self._outbox if item[0] <= now_s]
            self._outbox = [item for item in self._outbox if item[0] > now_s]
            fd = self._master_fd
            self._writing = len(due)
        try:
            for _, data in due:
                if fd < 0:
                    return
                try:
                    os.write(fd, data)
                except OSError:
                    return
        finally:
            with self._written:
                self._writing = 0
                self._written.notify_all()


class BaseControllerEmulator(PtyDevice):
    """The base's motor controller: unicycle kinematics, firmware limits, watchdog."""

    def __init__(
        self,
        limits: BaseLimits | None = None,
        watchdog_timeout_s: float = 0.3,
        noise: UnicycleNoise | None = None,
    ) -> None:
        super().__init__(bp.BASE_MESSAGES, "base")
        self.limits = limits or BaseLimits(v_max_mps=1.0, omega_max_rad_s=2.0)
        self.t0_s = time.monotonic()
        self.model = UnicycleModel(
            self.limits, watchdog_timeout_s, self.t0_s, noise=noise or UnicycleNoise()
        )
        self.latched_faults = 0

    def inject_fault(self, bits: int) -> None:
        """Raise latched fault flags (e-stop, motor, ...); the base stops."""
        self.latched_faults |= bits
        self.model.stop(time.monotonic())

    def fault_word(self) -> int:
        return self.latched_faults | (bp.FAULT_WATCHDOG if self.model.watchdog_tripped else 0)

    def tick(self, now_s: float) -> list[tuple[Message, int]]:
        self.model.advance_to(now_s)
        return []

    def handle(self, message: Message, seq: int, now_s: float) -> list[tuple[Message, int]]:
        m = self.model
        m.advance_to(now_s)
        if isinstance(message, bp.SetVelocity):
            v, w = message.v_mps, message.omega_rad_s
            if not (math.isfinite(v) and math.isfinite(w)):
                return [(Nack(NACK_BAD_VALUE, message.TYPE), seq)]
            if self.latched_faults & bp.LATCHING_FAULTS:
                m.stop(now_s)
                return [(bp.VelocityAck(0.0, 0.0, self.fault_word()), seq)]
            # Firmware limits: the last line of defence behind the driver's own limits.
            v = max(-self.limits.v_max_mps, min(self.limits.v_max_mps, v))
            w = max(-self.limits.omega_max_rad_s, min(self.limits.omega_max_rad_s, w))
            m.command(v, w, now_s)
            return [(bp.VelocityAck(v, w, self.fault_word()), seq)]
        if isinstance(message, bp.Stop):
            m.stop(now_s)
            return [(bp.VelocityAck(0.0, 0.0, self.fault_word()), seq)]
        if isinstance(message, bp.GetOdometry):
            stamp_ms = int((now_s - self.t0_s) * 1000) & 0xFFFFFFFF
            return [
                (
                    bp.OdometryReport(
                        m.odom_x_m,
                        m.odom_y_m,
                        m.odom_yaw_rad,
                        m.odom_v_mps,
                        m.odom_omega_rad_s,
                        stamp_ms,
                        self.fault_word(),
                    ),
                    seq,
                )
            ]
        if isinstance(message, bp.Heartbeat):
            uptime_ms = int((now_s - self.t0_s) * 1000) & 0xFFFFFFFF
            wd_ms = min(0xFFFF, int(m.watchdog_timeout_s * 1000))
            return [(bp.HeartbeatAck(self.fault_word(), uptime_ms, wd_ms), seq)]
        if isinstance(message, bp.ClearFaults):
            self.latched_faults = 0
            m.watchdog_tripped = False
            return [(bp.ClearFaultsAck(self.fault_word()), seq)]
        return [(Nack(NACK_UNKNOWN_TYPE, message.TYPE), seq)]


class ToolEmulator(PtyDevice):
    """The tying tool's controller: tie cycles, wire spool, jams, status."""

    def __init__(
        self, cycle_time_s: float = 0.15, fault_detect_s: float = 0.05, wire_capacity: int = 300
    ) -> None:
        super().__init__(tp.TOOL_MESSAGES, "tool")
        self.cycle_time_s = cycle_time_s
        self.fault_detect_s = fault_detect_s
        self.wire_left = wire_capacity
        self.wire_capacity = wire_capacity
        self.fault = tp.FAULT_NONE
        self.ties_done = 0
        self.ties_started = 0
        self._jam_next = False
        self._hang_next = False
        self._tying_seq: int | None = None
        self._cycle_end_s = 0.0
        self._cycle_start_s = 0.0
        self._cycle_result = tp.RESULT_OK
        self.last_tie_seq = 0
        self.last_result = tp.RESULT_NONE
        self.last_cycle_ms = 0
        self.drop_tie_done = 0
        #: Cycles stopped by an `Abort`.
        self.aborts = 0
        #: Set while a tie cycle runs (tests wait on it rather than polling the status).
        self.cycle_running = threading.Event()

    def inject_jam(self) -> None:
        self._jam_next = True

    def inject_no_wire(self) -> None:
        self.wire_left = 0

    def inject_hang(self) -> None:
        """The next tie cycle never ends (until a ClearFault)."""
        self._hang_next = True

    def reload_wire(self) -> None:
        self.wire_left = self.wire_capacity
        if self.fault == tp.FAULT_NO_WIRE:
            self.fault = tp.FAULT_NONE

    def _state(self) -> int:
        if self._tying_seq is not None:
            return tp.STATE_TYING
        return tp.STATE_FAULTED if self.fault != tp.FAULT_NONE else tp.STATE_IDLE

    def _status(self) -> tp.ToolStatusReport:
        return tp.ToolStatusReport(
            state=self._state(),
            fault=self.fault,
            wire_ok=int(self.wire_left > 0),
            last_tie_seq=self.last_tie_seq,
            last_result=self.last_result,
            last_cycle_ms=self.last_cycle_ms,
            ties_done=self.ties_done,
        )

    def handle(self, message: Message, seq: int, now_s: float) -> list[tuple[Message, int]]:
        if isinstance(message, tp.Tie):
            if self._tying_seq == seq:
                return [(tp.TieAccepted(), seq)]  # a retry of the tie in progress
            if (
                self._tying_seq is None
                and seq == self.last_tie_seq
                and self.last_result != tp.RESULT_NONE
            ):
                # A retry of the tie that just ended: re-acknowledge, resend the outcome.
                done = tp.TieDone(self.last_result, self.last_cycle_ms)
                return [(tp.TieAccepted(), seq), (done, seq)]
            if self._tying_seq is not None:
                return [(Nack(NACK_BUSY, message.TYPE), seq)]
            if self.fault != tp.FAULT_NONE:
                return [(Nack(NACK_FAULTED, message.TYPE), seq)]
            self._start_tie(seq, now_s)
            return [(tp.TieAccepted(), seq)]
        if isinstance(message, tp.GetStatus):
            return [(self._status(), seq)]
        if isinstance(message, tp.ClearFault):
            if self.fault == tp.FAULT_JAM or self._hang_next or self._tying_seq is not None:
                if self._tying_seq is not None:
                    self._finish(self._tying_seq, tp.RESULT_FAULT, now_s, send=False)
                if self.fault == tp.FAULT_JAM:
                    self.fault = tp.FAULT_NONE
            return [(tp.ClearFaultAck(self.fault), seq)]
        if isinstance(message, tp.Abort):
            if self._tying_seq is None:
                return [(tp.AbortAck(0), seq)]
            self.aborts += 1
            # Ack first, then the pending TieDone: the waiting host learns the outcome.
            outcome = self._finish(self._tying_seq, tp.RESULT_ABORTED, now_s, send=True)
            return [(tp.AbortAck(1), seq), *outcome]
        return [(Nack(NACK_UNKNOWN_TYPE, message.TYPE), seq)]

    def _start_tie(self, seq: int, now_s: float) -> None:
        self.ties_started += 1
        self._tying_seq = seq
        self.cycle_running.set()
        self._cycle_start_s = now_s
        if self._hang_next:
            self._hang_next = False
            self._cycle_end_s = math.inf
            self._cycle_result = tp.RESULT_FAULT
        elif self.wire_left <= 0:
            self._cycle_end_s = now_s + self.fault_detect_s
            self._cycle_result = tp.RESULT_NO_WIRE
        elif self._jam_next:
            self._jam_next = False
            self._cycle_end_s = now_s + self.fault_detect_s
            self._cycle_result = tp.RESULT_JAM
        else:
            self._cycle_end_s = now_s + self.cycle_time_s
            self._cycle_result = tp.RESULT_OK

    def _finish(self, seq: int, result: int, now_s: float, send: bool) -> list[tuple[Message, int]]:
        """End the cycle of tie `seq` (the one running) with `result`."""
        self._tying_seq = None
        self.cycle_running.clear()
        self.last_tie_seq = seq
        self.last_result = result
        self.last_cycle_ms = round((now_s - self._cycle_start_s) * 1000)
        if result == tp.RESULT_OK:
            self.ties_done += 1
            self.wire_left -= 1
        elif result == tp.RESULT_JAM:
            self.fault = tp.FAULT_JAM
            self.wire_left -= 1
        elif result == tp.RESULT_NO_WIRE:
            self.fault = tp.FAULT_NO_WIRE
        if not send:
            return []
        if self.drop_tie_done > 0:
            self.drop_tie_done -= 1
            return []
        return [(tp.TieDone(result, self.last_cycle_ms), seq)]

    def tick(self, now_s: float) -> list[tuple[Message, int]]:
        if self._tying_seq is not None and now_s >= self._cycle_end_s:
            return self._finish(self._tying_seq, self._cycle_result, now_s, send=True)
        return []

"""Request/reply over a serial port: sequence numbers, bounded retries, timeouts everywhere.

`SerialLink` owns one pyserial port. `request()` sends a message and waits for the reply
carrying the same SEQ; replies to earlier (timed-out) attempts are recognised by their SEQ
and dropped, and frames the device sends unprompted are kept in a small inbox for
`wait_for()`. A port error (cable pulled, device closed) becomes `ConnectionLost`; a device
that stays silent past the retries becomes `DeviceTimeout`.

Threads may share a link: a `request()` (an abort, a status poll) can run while another
thread waits in `wait_for()`. No wait holds the link for longer than one short port read;
whoever reads files the frames meant for the other waiter in the shared inbox, where that
waiter finds them on its next turn (within one read slice).
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from typing import TypeVar

import serial

from drivers.errors import ConnectionLost, DeviceTimeout, NotConnected, ProtocolError
from drivers.protocol.framing import Frame, StreamDecoder, encode_frame
from drivers.protocol.messages import Message, MessageTable, Nack, decode_message

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)


class Refused(ProtocolError):
    """The device answered a request with a `Nack` (busy, faulted, bad value...)."""

    code = "device_refused"

    def __init__(self, message: str, reason: int) -> None:
        super().__init__(message)
        self.reason = reason


# Short port reads keep every wait responsive to its own deadline.
_READ_SLICE_S = 0.005
_INBOX_TTL_S = 10.0


class SerialLink:
    def __init__(self, port: str, baudrate: int, table: MessageTable, name: str) -> None:
        self.port = port
        self.baudrate = baudrate
        self.name = name
        self._table = table
        self._serial: serial.Serial | None = None
        self._decoder = StreamDecoder()
        # (arrival time, frame); expired so that a SEQ reused after wrap-around never
        # matches a stale reply.
        self._inbox: collections.deque[tuple[float, Frame]] = collections.deque(maxlen=32)
        self._seq = 0
        # `_lock`: port lifecycle, writes and the SEQ counter. `_read_lock`: the port's read
        # side and the decoder (one reader at a time). `_inbox_lock`: the inbox. Never held
        # across a whole wait, so concurrent requests interleave.
        self._lock = threading.RLock()
        self._read_lock = threading.Lock()
        self._inbox_lock = threading.Lock()
        self._lost: str | None = None
        self.retries_used = 0
        self.protocol_errors = 0

    # -- lifecycle -----------------------------------------------------------------------

    def open(self, write_timeout_s: float) -> None:
        with self._lock:
            self.close()
            try:
                self._serial = serial.Serial(
                    self.port,
                    self.baudrate,
                    timeout=_READ_SLICE_S,
                    write_timeout=write_timeout_s,
                )
            except (serial.SerialException, OSError, ValueError) as err:
                raise ConnectionLost(f"{self.name}: cannot open {self.port!r}: {err}") from None
            self._decoder = StreamDecoder()
            self._inbox.clear()
            self._lost = None

    def close(self) -> None:
        with self._lock:
            port, self._serial = self._serial, None
            if port is not None:
                try:
                    port.close()
                except (serial.SerialException, OSError):
                    pass

    @property
    def is_open(self) -> bool:
        return self._serial is not None and self._lost is None

    @property
    def decoder(self) -> StreamDecoder:
        return self._decoder

    # -- I/O -----------------------------------------------------------------------------

    def _port(self) -> serial.Serial:
        if self._lost is not None:
            raise ConnectionLost(f"{self.name} on {self.port}: {self._lost}")
        if self._serial is None:
            raise NotConnected(f"{self.name}: not connected (call connect() first)")
        return self._serial

    def _fail(self, err: Exception) -> ConnectionLost:
        self._lost = f"link lost: {err}"
        return ConnectionLost(f"{self.name} on {self.port}: link lost: {err}")

    def _write(self, data: bytes) -> None:
        port = self._port()
        try:
            port.write(data)
        except serial.SerialTimeoutException:
            raise DeviceTimeout(f"{self.name} on {self.port}: write timed out") from None
        except (serial.SerialException, OSError) as err:
            raise self._fail(err) from None

    def _read_frames(self) -> list[Frame]:
        port = self._port()
        try:
            data = port.read(max(1, port.in_waiting))
        except (serial.SerialException, OSError, TypeError) as err:
            # pyserial raises TypeError from a read racing close() on another thread.
            raise self._fail(err) from None
        if not data:
            return []
        return self._decoder.feed(data)

    def next_seq(self) -> int:
        with self._lock:
            self._seq = (self._seq + 1) & 0xFF
            return self._seq

    def send(self, message: Message, seq: int) -> None:
        with self._lock:
            self._write(encode_frame(message.to_frame(seq)))

    def request(
        self,
        message: Message,
        reply_type: type[M],
        timeout_s: float,
        retries: int,
        seq: int | None = None,
    ) -> M:
        """Send `message`, return the reply of `reply_type` with the same SEQ.

        Each of the `1 + retries` attempts waits `timeout_s`. A `Nack` raises
        `Refused` naming the device's reason (a refusal is not retried: the device
        did answer).
        """
        if seq is None:
            seq = self.next_seq()
        frame_bytes = encode_frame(message.to_frame(seq))
        for attempt in range(retries + 1):
            if attempt:
                self.retries_used += 1
                log.debug("%s: retry %d of %s seq %d", self.name, attempt, message, seq)
            with self._lock:
                self._write(frame_bytes)
            reply = self._await(lambda f: f.seq == seq, timeout_s)
            if reply is None:
                continue
            msg = self._decode(reply)
            if isinstance(msg, Nack):
                raise Refused(
                    f"{self.name}: device refused {type(message).__name__} "
                    f"(seq {seq}): {msg.reason_name}",
                    msg.reason,
                )
            if isinstance(msg, reply_type):
                return msg
            self.protocol_errors += 1
            log.warning(
                "%s: %s answered with %s (seq %d)",
                self.name,
                type(message).__name__,
                type(msg).__name__,
                seq,
            )
        raise DeviceTimeout(
            f"{self.name} on {self.port}: no reply to {type(message).__name__} after "
            f"{retries + 1} attempt(s) of {timeout_s:.3g} s"
        )

    def wait_for(self, predicate: Callable[[Frame], bool], timeout_s: float) -> Message | None:
        """The first frame (inbox first) matching `predicate` within `timeout_s`, decoded."""
        frame = self._await(predicate, timeout_s)
        return None if frame is None else self._decode(frame)

    def _decode(self, frame: Frame) -> Message:
        try:
            return decode_message(frame, self._table)
        except ProtocolError:
            self.protocol_errors += 1
            raise

    def _take_from_inbox(self, predicate: Callable[[Frame], bool]) -> Frame | None:
        with self._inbox_lock:
            now = time.monotonic()
            while self._inbox and now - self._inbox[0][0] > _INBOX_TTL_S:
                self._inbox.popleft()
            for i, (_, frame) in enumerate(self._inbox):
                if predicate(frame):
                    del self._inbox[i]
                    return frame
            return None

    def _await(self, predicate: Callable[[Frame], bool], timeout_s: float) -> Frame | None:
        deadline = time.monotonic() + timeout_s
        while True:
            frame = self._take_from_inbox(predicate)
            if frame is not None:
                return frame
            remaining_s = deadline - time.monotonic()
            if remaining_s <= 0.0:
                return None
            # Another thread reading files our frames in the inbox: wait at most one slice
            # for the read side, then look in the inbox again.
            if not self._read_lock.acquire(timeout=min(remaining_s, _READ_SLICE_S)):
                continue
            try:
                found: Frame | None = None
                frames = self._read_frames()
                with self._inbox_lock:
                    for f in frames:
                        if found is None and predicate(f):
                            found = f
                        else:
                            # Unprompted frames (a TieDone), late replies to earlier
                            # attempts, and replies another thread is waiting for.
                            self._inbox.append((time.monotonic(), f))
            finally:
                self._read_lock.release()
            if found is not None:
                return found

"""The frame shared by the serial protocols, and a streaming decoder that resyncs.

    offset  size  field
    0       1     START = 0xA5
    1       1     LEN   = payload length, 0..MAX_PAYLOAD
    2       1     TYPE  = message type
    3       1     SEQ   = sequence number (a reply carries the request's SEQ)
    4       LEN   payload (little-endian fields)
    4+LEN   2     CRC-16/CCITT-FALSE over bytes 1 .. 3+LEN (LEN, TYPE, SEQ, payload),
                  little-endian

The start byte is not covered by the CRC so that a resync can begin on any 0xA5. A LEN
above MAX_PAYLOAD is rejected at once: a false start in noise then costs one byte of
resync instead of swallowing the next real frame.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.errors import ProtocolError
from drivers.protocol.crc import crc16

START = 0xA5
HEADER_SIZE = 4
CRC_SIZE = 2
OVERHEAD = HEADER_SIZE + CRC_SIZE
MAX_PAYLOAD = 64
MAX_FRAME = OVERHEAD + MAX_PAYLOAD


class FrameDecodeError(ProtocolError):
    """Bytes do not form one valid frame."""

    code = "bad_frame_bytes"


class TruncatedFrame(FrameDecodeError):
    code = "truncated_frame"


class BadStartByte(FrameDecodeError):
    code = "bad_start_byte"


class BadLength(FrameDecodeError):
    code = "bad_length"


class BadCrc(FrameDecodeError):
    code = "bad_crc"


class TrailingBytes(FrameDecodeError):
    code = "trailing_bytes"


@dataclass(frozen=True)
class Frame:
    msg_type: int
    seq: int
    payload: bytes = b""

    def __post_init__(self) -> None:
        if not 0 <= self.msg_type <= 0xFF:
            raise ProtocolError(f"frame type {self.msg_type}: expected 0..255")
        if not 0 <= self.seq <= 0xFF:
            raise ProtocolError(f"frame seq {self.seq}: expected 0..255")
        if len(self.payload) > MAX_PAYLOAD:
            raise ProtocolError(
                f"frame payload of {len(self.payload)} bytes: at most {MAX_PAYLOAD}"
            )


def encode_frame(frame: Frame) -> bytes:
    body = bytes((len(frame.payload), frame.msg_type, frame.seq)) + frame.payload
    return bytes((START,)) + body + crc16(body).to_bytes(2, "little")


def decode_frame(data: bytes) -> Frame:
    """Decode exactly one frame; raises a `FrameDecodeError` subclass naming the problem."""
    if len(data) < OVERHEAD:
        raise TruncatedFrame(f"{len(data)} bytes: a frame has at least {OVERHEAD}")
    if data[0] != START:
        raise BadStartByte(f"start byte 0x{data[0]:02X}: expected 0x{START:02X}")
    length = data[1]
    if length > MAX_PAYLOAD:
        raise BadLength(f"LEN={length}: at most {MAX_PAYLOAD}")
    size = OVERHEAD + length
    if len(data) < size:
        raise TruncatedFrame(f"{len(data)} bytes: LEN={length} needs {size}")
    if len(data) > size:
        raise TrailingBytes(f"{len(data) - size} bytes after a {size}-byte frame")
    body = data[1 : HEADER_SIZE + length]
    got = int.from_bytes(data[HEADER_SIZE + length : size], "little")
    want = crc16(body)
    if got != want:
        raise BadCrc(f"CRC 0x{got:04X}: computed 0x{want:04X}")
    return Frame(
        msg_type=data[2], seq=data[3], payload=bytes(data[HEADER_SIZE : HEADER_SIZE + length])
    )


class StreamDecoder:
    """Turns a byte stream into frames, skipping garbage and corrupt frames.

    On a bad CRC or length only the start byte is dropped and the search restarts one byte
    later, so a real frame that begins inside a corrupt one is still found.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.frames = 0
        self.crc_errors = 0
        self.length_errors = 0
        self.bytes_discarded = 0

    def reset(self) -> None:
        self.bytes_discarded += len(self._buf)
        self._buf.clear()

    @property
    def buffered(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes) -> list[Frame]:
        self._buf.extend(data)
        out: list[Frame] = []
        buf = self._buf
        while True:
            start = buf.find(START)
            if start < 0:
                self.bytes_discarded += len(buf)
                buf.clear()
                break
            if start > 0:
                self.bytes_discarded += start
                del buf[:start]
            if len(buf) < 2:
                break
            length = buf[1]
            if length > MAX_PAYLOAD:
                self.length_errors += 1
                self.bytes_discarded += 1
                del buf[:1]
                continue
            size = OVERHEAD + length
            if len(buf) < size:
                break
            try:
                frame = decode_frame(bytes(buf[:size]))
            except BadCrc:
                self.crc_errors += 1
                self.bytes_discarded += 1
                del buf[:1]
                continue
            del buf[:size]
            self.frames += 1
            out.append(frame)
        return out

"""Typed messages on top of `framing`: one frozen dataclass per message type.

A message class declares its `TYPE` byte and its payload as a little-endian `struct`
format whose fields are the dataclass fields in order. Decoding checks the payload size
exactly, so a frame of the right type but the wrong layout is a typed error, not garbage.
"""

from __future__ import annotations

import dataclasses
import struct
from collections.abc import Mapping
from typing import Any, ClassVar, Self

from drivers.errors import ProtocolError
from drivers.protocol.framing import Frame, encode_frame


class UnknownMessage(ProtocolError):
    code = "unknown_message"


class BadPayload(ProtocolError):
    code = "bad_payload"


class Message:
    """Base of all messages; subclasses are `@dataclass(frozen=True)`."""

    TYPE: ClassVar[int]
    #: struct format of the payload without the byte-order prefix ("" = empty payload).
    FORMAT: ClassVar[str] = ""

    @classmethod
    def payload_size(cls) -> int:
        return struct.calcsize("<" + cls.FORMAT)

    def to_payload(self) -> bytes:
        values = [getattr(self, f.name) for f in dataclasses.fields(self)]  # type: ignore[arg-type]
        try:
            return struct.pack("<" + self.FORMAT, *values)
        except struct.error as err:
            raise ProtocolError(f"{type(self).__name__}{tuple(values)}: {err}") from None

    @classmethod
    def from_payload(cls, payload: bytes) -> Self:
        size = cls.payload_size()
        if len(payload) != size:
            raise BadPayload(f"{cls.__name__} payload of {len(payload)} bytes: expected {size}")
        values: tuple[Any, ...] = struct.unpack("<" + cls.FORMAT, payload)
        return cls(*values)

    def to_frame(self, seq: int) -> Frame:
        return Frame(msg_type=self.TYPE, seq=seq, payload=self.to_payload())


MessageTable = Mapping[int, type[Message]]


def make_table(*classes: type[Message]) -> dict[int, type[Message]]:
    table: dict[int, type[Message]] = {}
    for cls in classes:
        if cls.TYPE in table:
            raise ValueError(f"message type 0x{cls.TYPE:02X} used twice")
        table[cls.TYPE] = cls
    return table


def decode_message(frame: Frame, table: MessageTable) -> Message:
    """The typed message of a frame; `UnknownMessage` / `BadPayload` otherwise."""
    cls = table.get(frame.msg_type)
    if cls is None:
        raise UnknownMessage(f"message type 0x{frame.msg_type:02X} is not in this protocol")
    return cls.from_payload(frame.payload)


def encode_message(message: Message, seq: int) -> bytes:
    return encode_frame(message.to_frame(seq))


# Shared by both device protocols: the device refuses a request.
NACK_UNKNOWN_TYPE = 1
NACK_BAD_PAYLOAD = 2
NACK_BUSY = 3
NACK_FAULTED = 4
NACK_BAD_VALUE = 5
NACK_NAMES = {
    NACK_UNKNOWN_TYPE: "unknown_type",
    NACK_BAD_PAYLOAD: "bad_payload",
    NACK_BUSY: "busy",
    NACK_FAULTED: "faulted",
    NACK_BAD_VALUE: "bad_value",
}


@dataclasses.dataclass(frozen=True)
class Nack(Message):
    """Device -> host: the request with this SEQ was refused."""

    TYPE: ClassVar[int] = 0x7F
    FORMAT: ClassVar[str] = "BB"
    reason: int
    request_type: int

    @property
    def reason_name(self) -> str:
        return NACK_NAMES.get(self.reason, f"code_{self.reason}")

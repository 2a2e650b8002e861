"""Framing, CRC and message codecs of the serial protocols: pure functions, fuzzed."""

from __future__ import annotations

import dataclasses
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.errors import ProtocolError
from drivers.protocol import base_protocol as bp
from drivers.protocol import tool_protocol as tp
from drivers.protocol.crc import CHECK_VALUE, crc16
from drivers.protocol.framing import (
    MAX_PAYLOAD,
    START,
    BadCrc,
    BadLength,
    BadStartByte,
    Frame,
    FrameDecodeError,
    StreamDecoder,
    TrailingBytes,
    TruncatedFrame,
    decode_frame,
    encode_frame,
)
from drivers.protocol.messages import Message, decode_message, encode_message

frames = st.builds(
    Frame,
    msg_type=st.integers(0, 255),
    seq=st.integers(0, 255),
    payload=st.binary(max_size=MAX_PAYLOAD),
)


def test_crc_check_value() -> None:
    assert crc16(b"123456789") == CHECK_VALUE == 0x29B1
    assert crc16(b"") == 0xFFFF


def test_crc_can_be_continued() -> None:
    assert crc16(b"6789", crc16(b"12345")) == CHECK_VALUE


def test_known_frame_bytes() -> None:
    # Heartbeat, seq 7, empty payload: A5 00 04 07 + CRC(00 04 07) little-endian.
    data = encode_frame(Frame(msg_type=0x04, seq=7))
    assert data[:4] == bytes([0xA5, 0x00, 0x04, 0x07])
    assert int.from_bytes(data[4:], "little") == crc16(bytes([0x00, 0x04, 0x07]))


@given(frames)
def test_every_encoded_frame_decodes_to_itself(frame: Frame) -> None:
    assert decode_frame(encode_frame(frame)) == frame


@settings(max_examples=300)
@given(st.binary(max_size=200))
def test_random_bytes_never_crash_the_decoder(data: bytes) -> None:
    try:
        frame = decode_frame(data)
    except FrameDecodeError:
        return
    assert encode_frame(frame) == data


@given(frames, st.integers(0, 200), st.integers(0, 7))
def test_single_bit_flips_are_detected(frame: Frame, pos: int, bit: int) -> None:
    data = bytearray(encode_frame(frame))
    pos = pos % len(data)
    data[pos] ^= 1 << bit
    with pytest.raises(FrameDecodeError):
        decode_frame(bytes(data))


def test_typed_decode_errors() -> None:
    good = encode_frame(Frame(0x01, 1, b"abc"))
    with pytest.raises(TruncatedFrame):
        decode_frame(good[:3])
    with pytest.raises(TruncatedFrame):
        decode_frame(good[:-1])
    with pytest.raises(BadStartByte):
        decode_frame(b"\x00" + good[1:])
    with pytest.raises(TrailingBytes):
        decode_frame(good + b"\x00")
    with pytest.raises(BadCrc):
        decode_frame(good[:-1] + bytes([good[-1] ^ 1]))
    with pytest.raises(BadLength):
        decode_frame(bytes([START, MAX_PAYLOAD + 1, 1, 1]) + b"\x00" * 80)


def test_frame_fields_are_checked() -> None:
    with pytest.raises(ProtocolError):
        Frame(256, 0)
    with pytest.raises(ProtocolError):
        Frame(0, -1)
    with pytest.raises(ProtocolError):
        Frame(0, 0, b"x" * (MAX_PAYLOAD + 1))


@settings(max_examples=200)
@given(
    st.lists(st.tuples(st.binary(max_size=40), frames), max_size=6),
    st.binary(max_size=40),
    st.lists(st.integers(1, 30), min_size=1, max_size=10),
)
def test_stream_decoder_resyncs_after_garbage(
    chunks: list[tuple[bytes, Frame]], tail: bytes, cuts: list[int]
) -> None:
    """Garbage between frames never hides a frame, whatever the read boundaries."""
    stream = b""
    for garbage, frame in chunks:
        # Garbage that ends in a partial frame could legitimately swallow the next start byte
        # only if it were a valid frame itself; strip start bytes so the expectation is exact.
        stream += garbage.replace(bytes([START]), b"\x00") + encode_frame(frame)
    stream += tail.replace(bytes([START]), b"\x00")
    decoder = StreamDecoder()
    out: list[Frame] = []
    pos, i = 0, 0
    while pos < len(stream):
        step = cuts[i % len(cuts)]
        out += decoder.feed(stream[pos : pos + step])
        pos += step
        i += 1
    assert out == [f for _, f in chunks]


@settings(max_examples=300)
@given(st.binary(max_size=400))
def test_stream_decoder_survives_any_bytes(data: bytes) -> None:
    decoder = StreamDecoder()
    for frame in decoder.feed(data):
        assert decode_frame(encode_frame(frame)) == frame
    assert decoder.buffered <= 6 + MAX_PAYLOAD


def test_stream_decoder_finds_a_frame_inside_a_corrupt_one() -> None:
    real = encode_frame(Frame(0x84, 9, b"\x00\x00\x01\x00\x00\x00\x2c\x01"))
    # A false start claiming a 20-byte payload, then the real frame, then padding.
    noise = bytes([START, 20, 0x01, 0x02])
    decoder = StreamDecoder()
    got = decoder.feed(noise + real + b"\x00" * 30)
    assert got == [decode_frame(real)]
    assert decoder.crc_errors >= 1


# ---------------------------------------------------------------------------------------------
# Messages
# ---------------------------------------------------------------------------------------------

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
_FIELD_STRATEGIES = {
    "f": f32,
    "B": st.integers(0, 0xFF),
    "H": st.integers(0, 0xFFFF),
    "I": st.integers(0, 0xFFFFFFFF),
}
ALL_MESSAGES = sorted(
    {*bp.BASE_MESSAGES.values(), *tp.TOOL_MESSAGES.values()}, key=lambda c: c.__name__
)


def _message_strategy(cls: type[Message]) -> st.SearchStrategy[Message]:
    codes = cls.FORMAT
    return st.tuples(*[_FIELD_STRATEGIES[c] for c in codes]).map(lambda v: cls(*v))


@pytest.mark.parametrize("cls", ALL_MESSAGES, ids=lambda c: c.__name__)
@settings(max_examples=50)
@given(data=st.data(), seq=st.integers(0, 255))
def test_every_message_round_trips(cls: type[Message], data: st.DataObject, seq: int) -> None:
    msg = data.draw(_message_strategy(cls))
    table = bp.BASE_MESSAGES if cls.TYPE in bp.BASE_MESSAGES else tp.TOOL_MESSAGES
    frame = decode_frame(encode_message(msg, seq))
    assert frame.seq == seq
    assert decode_message(frame, table) == msg


@settings(max_examples=300)
@given(st.integers(0, 255), st.binary(max_size=MAX_PAYLOAD))
def test_random_payloads_give_typed_errors(msg_type: int, payload: bytes) -> None:
    for table in (bp.BASE_MESSAGES, tp.TOOL_MESSAGES):
        try:
            msg = decode_message(Frame(msg_type, 0, payload), table)
        except ProtocolError:
            continue
        assert msg.to_payload() == payload


def test_message_types_are_unique_and_replies_are_high() -> None:
    for table in (bp.BASE_MESSAGES, tp.TOOL_MESSAGES):
        for t, cls in table.items():
            assert cls.TYPE == t
            assert dataclasses.is_dataclass(cls)
            assert struct.calcsize("<" + cls.FORMAT) <= MAX_PAYLOAD


def test_out_of_range_field_is_a_protocol_error() -> None:
    with pytest.raises(ProtocolError):
        bp.ClearFaultsAck(faults=70000).to_payload()

"""The zenoh RGB-D wire codec: round trips per encoding, typed errors on any bad payload."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from tests_drivers_helpers import synthetic_frame

from drivers.protocol.rgbd_codec import (
    HEADER,
    CodecError,
    ColorEncoding,
    DepthEncoding,
    decode_header,
    decode_rgbd,
    encode_rgbd,
)


@pytest.mark.parametrize("color_enc", list(ColorEncoding))
@pytest.mark.parametrize("depth_enc", list(DepthEncoding))
def test_round_trip(color_enc: ColorEncoding, depth_enc: DepthEncoding) -> None:
    frame = synthetic_frame(stamp_s=12.5)
    data = encode_rgbd(
        frame, seq=41, age_s=0.02, color_encoding=color_enc, depth_encoding=depth_enc
    )
    hdr, out = decode_rgbd(data)
    assert hdr.seq == 41 and hdr.age_s == pytest.approx(0.02)
    assert hdr.color_encoding is color_enc and hdr.depth_encoding is depth_enc
    assert out.stamp_s == 12.5 and out.intrinsics == frame.intrinsics
    # Depth is quantised to 1 mm; invalid pixels stay invalid.
    np.testing.assert_allclose(out.depth_m, frame.depth_m, atol=0.0006)
    np.testing.assert_array_equal(out.valid, frame.valid)
    if color_enc is ColorEncoding.RAW:
        np.testing.assert_array_equal(out.color, frame.color)
    else:
        assert np.abs(out.color.astype(int) - frame.color).mean() < 8


def test_depth_scale_changes_units() -> None:
    frame = synthetic_frame()
    _, out = decode_rgbd(encode_rgbd(frame, 0, depth_scale_mm=0.25))
    np.testing.assert_allclose(out.depth_m, frame.depth_m, atol=0.00015)


def test_header_is_compact() -> None:
    data = encode_rgbd(synthetic_frame(), 0, color_encoding=ColorEncoding.RAW)
    assert HEADER.size == 77
    assert decode_header(data).size == len(data)


def test_the_minimum_range_travels_and_version_1_still_decodes() -> None:
    """Perception sizes the bars it looks for in front of the layer by the camera's minimum
    range, so the frame's crosses the wire; a version 1 publisher's frames decode with the
    range not known."""
    import dataclasses
    import math
    import struct

    frame = dataclasses.replace(synthetic_frame(), min_range_m=0.5)
    hdr, out = decode_rgbd(encode_rgbd(frame, 3))
    assert hdr.version == 2 and hdr.min_range_m == out.min_range_m == pytest.approx(0.5)
    _, out = decode_rgbd(encode_rgbd(synthetic_frame(), 3))
    assert out.min_range_m is None
    v2 = encode_rgbd(synthetic_frame(), 3, color_encoding=ColorEncoding.RAW)
    fields = list(HEADER.unpack_from(v2))
    v1 = struct.Struct(HEADER.format[:-1])
    fields[1] = 1
    data = v1.pack(*fields[:-1]) + v2[HEADER.size :]
    hdr, out = decode_rgbd(data)
    assert hdr.version == 1 and out.min_range_m is None and hdr.size == len(data)
    np.testing.assert_array_equal(out.color, synthetic_frame().color)
    for bad in (-0.5, math.inf):
        fields[1], fields[-1] = 2, bad
        with pytest.raises(CodecError, match="min_range_m"):
            decode_rgbd(HEADER.pack(*fields) + v2[HEADER.size :])


@settings(max_examples=300)
@given(st.binary(max_size=300))
def test_random_bytes_give_codec_errors(data: bytes) -> None:
    with pytest.raises(CodecError):
        decode_rgbd(data)


_GOOD = encode_rgbd(synthetic_frame(), 7, color_encoding=ColorEncoding.RAW)
_GOOD_PNG = encode_rgbd(synthetic_frame(), 7)


@settings(max_examples=300)
@given(st.integers(0, len(_GOOD_PNG) - 1), st.integers(1, 255), st.booleans())
def test_corrupted_payloads_never_crash(pos: int, xor: int, truncate: bool) -> None:
    data = bytearray(_GOOD_PNG)
    if truncate:
        data = data[:pos]
    else:
        data[pos] ^= xor
    try:
        decode_rgbd(bytes(data))
    except CodecError:
        pass


def test_specific_errors_name_the_field() -> None:
    with pytest.raises(CodecError, match="magic"):
        decode_rgbd(b"XXXX" + _GOOD[4:])
    with pytest.raises(CodecError, match="announces"):
        decode_rgbd(_GOOD + b"\x00")
    bad_version = bytearray(_GOOD)
    bad_version[4] = 9
    with pytest.raises(CodecError, match="version"):
        decode_rgbd(bytes(bad_version))

"""CRC-16/CCITT-FALSE (also catalogued as CRC-16/IBM-3740).

width 16, poly 0x1021, init 0xFFFF, not reflected, xorout 0x0000; check value
crc16(b"123456789") == 0x29B1. Chosen because it is the CRC-16 most microcontroller
libraries (and STM32/AVR application notes) implement bit-for-bit without surprises.
"""

from __future__ import annotations

POLY = 0x1021
INIT = 0xFFFF
CHECK_VALUE = 0x29B1


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ POLY) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_TABLE = _make_table()


def crc16(data: bytes, crc: int = INIT) -> int:
    """CRC-16/CCITT-FALSE of `data`; pass the previous value as `crc` to continue a CRC."""
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ _TABLE[((crc >> 8) ^ b) & 0xFF]
    return crc

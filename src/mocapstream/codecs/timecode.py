"""The time-code words Noitom's streams share: the SMPTE-like word (BVH 1.1 @54, Calc PNL bit 8)
and the wall-time word (BVH 2.x with flag bit 31, Calc PNL bit 9). One implementation for both
codecs, so the bit layouts and the range checks cannot drift apart."""

from __future__ import annotations

from collections import namedtuple

SmpteTime = namedtuple("SmpteTime", "hour minute second frame rate_code")
WallTime = namedtuple("WallTime", "hour minute second millisecond")


def decode_smpte(word: int) -> SmpteTime:
    """Frame bits 0-9, second 10-15, minute 16-21, hour 22-26, rate code 27-31."""
    return SmpteTime(
        (word >> 22) & 0x1F, (word >> 16) & 0x3F, (word >> 10) & 0x3F, word & 0x3FF, word >> 27
    )


def encode_smpte(hour: int, minute: int, second: int, frame: int, rate_code: int = 0) -> int:
    _check_bits(hour, 5, "hour"), _check_bits(minute, 6, "minute"), _check_bits(second, 6, "second")
    _check_bits(frame, 10, "frame"), _check_bits(rate_code, 5, "rate code")
    return frame | second << 10 | minute << 16 | hour << 22 | rate_code << 27


def decode_wall_time(word: int) -> WallTime:
    """2.x with flag bit 31: hour bits 0-4, minute 5-11, second 12-18, millisecond 19-31."""
    return WallTime(word & 0x1F, (word >> 5) & 0x7F, (word >> 12) & 0x7F, word >> 19)


def encode_wall_time(hour: int, minute: int, second: int, millisecond: int) -> int:
    _check_bits(hour, 5, "hour"), _check_bits(minute, 7, "minute"), _check_bits(second, 7, "second")
    _check_bits(millisecond, 13, "millisecond")
    return hour | minute << 5 | second << 12 | millisecond << 19


def _check_bits(value: int, bits: int, what: str) -> None:
    if not 0 <= value < (1 << bits):
        raise ValueError(f"{what} {value} does not fit in {bits} bits")


__all__ = [
    "SmpteTime",
    "WallTime",
    "decode_smpte",
    "decode_wall_time",
    "encode_smpte",
    "encode_wall_time",
]

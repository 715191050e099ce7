"""Typed decode errors. Every one subclasses ``mocapstream.DecodeError`` and has a stable ``kind``
label (used by the receiver to count malformed packets by kind) and a short, exact message."""

from __future__ import annotations

from ..errors import DecodeError


class TooShort(DecodeError):
    kind = "too-short"


class BadStartToken(DecodeError):
    kind = "bad-start-token"


class BadEndToken(DecodeError):
    kind = "bad-end-token"


class UnknownVersion(DecodeError):
    kind = "unknown-version"


class UnknownDeviceType(DecodeError):
    kind = "unknown-device-type"


class BadDataCount(DecodeError):
    """DataCount does not match the bytes held, or is not a whole number of blocks."""

    kind = "bad-data-count"


class BadFieldMask(DecodeError):
    """A Calc field mask that selects no field (a zero block size)."""

    kind = "bad-field-mask"


class TooManySegments(DecodeError):
    kind = "too-many-segments"


class BadLostWord(DecodeError):
    kind = "bad-lost-word"


class NonFiniteValue(DecodeError):
    kind = "non-finite"


class TrailerTooShort(DecodeError):
    kind = "trailer-too-short"


class Oversized(DecodeError):
    kind = "oversized"


class BadText(DecodeError):
    """A BVH string frame that is not ``index name v0 ... vN ||``."""

    kind = "bad-text"


class UnsupportedFormat(DecodeError):
    """A frame of a format we recognise but do not decode (Axis Studio's "Advanced" BVH)."""

    kind = "unsupported"


__all__ = [
    "BadDataCount",
    "BadEndToken",
    "BadFieldMask",
    "BadLostWord",
    "BadStartToken",
    "BadText",
    "DecodeError",
    "NonFiniteValue",
    "Oversized",
    "TooManySegments",
    "TooShort",
    "TrailerTooShort",
    "UnknownDeviceType",
    "UnknownVersion",
    "UnsupportedFormat",
]

"""Protobuf's wire format for messages whose shape never changes, encoded a batch at a time.

A Foxglove message of one skeleton always has the same fields in the same order; only its
doubles and its timestamp change. So a message is laid out once as a byte template with slots
(``compile``), and a batch of N messages is the template tiled N times with the doubles and the
timestamps written into their slots by numpy indexing: no per-field Python work per frame.

Every double is written as a fixed64 field even when it is 0 (proto3 would omit it); every
decoder reads that as the same message. The timestamp is the one varint that varies per frame,
so a template is compiled per encoded timestamp length (a handful over any capture).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

WIRE_VARINT, WIRE_FIXED64, WIRE_LEN = 0, 1, 2


def varint(value: int) -> bytes:
    """One unsigned varint (negative int64 values as protobuf writes them: 10 bytes)."""
    value &= (1 << 64) - 1
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def tag(field: int, wire_type: int) -> bytes:
    return varint(field << 3 | wire_type)


@dataclass(frozen=True)
class Doubles:
    """A run of ``count`` double fields numbered ``first``, ``first + 1``, ...; their values are
    value slots ``index`` .. ``index + count - 1`` of the message's value vector."""

    first: int
    count: int
    index: int


@dataclass(frozen=True)
class Stamp:
    """Where the timestamp's encoded body (a google.protobuf.Timestamp) goes, ``size`` bytes."""

    size: int


Part = bytes | Doubles | Stamp


def _size(parts: Sequence[Part]) -> int:
    total = 0
    for p in parts:
        if isinstance(p, bytes):
            total += len(p)
        elif isinstance(p, Doubles):
            total += sum(len(tag(p.first + j, WIRE_FIXED64)) + 8 for j in range(p.count))
        else:
            total += p.size
    return total


def submessage(field: int, parts: Sequence[Part]) -> list[Part]:
    """A length-delimited field holding ``parts``."""
    return [tag(field, WIRE_LEN) + varint(_size(parts)), *parts]


def string(field: int, text: str) -> bytes:
    data = text.encode()
    return tag(field, WIRE_LEN) + varint(len(data)) + data


def const_doubles(values: Sequence[float], first: int = 1) -> bytes:
    return b"".join(
        tag(first + i, WIRE_FIXED64) + np.float64(v).tobytes() for i, v in enumerate(values)
    )


@dataclass(frozen=True)
class Template:
    """A compiled message: its bytes with zeros in the slots, where each value's 8 bytes go
    (``value_at``: (K, 8) offsets, in value-slot order) and where the stamp's bytes go
    (``stamp_at``: (M, size) offsets)."""

    data: np.ndarray
    value_at: np.ndarray
    stamp_at: np.ndarray

    def fill(self, values: np.ndarray, stamps: np.ndarray) -> np.ndarray:
        """(N, len) bytes of N messages from (N, K) doubles and (N, size) stamp bodies."""
        n = len(values)
        out = np.tile(self.data, (n, 1))
        v = np.ascontiguousarray(values, dtype="<f8").view(np.uint8).reshape(n, -1, 8)
        out[:, self.value_at] = v
        if self.stamp_at.size:
            out[:, self.stamp_at] = stamps[:, None, :]
        return out


def compile_parts(parts: Sequence[Part], n_values: int) -> Template:
    data = bytearray()
    value_at = np.full((n_values, 8), -1, dtype=np.intp)
    stamp_at: list[list[int]] = []
    for p in parts:
        if isinstance(p, bytes):
            data += p
        elif isinstance(p, Doubles):
            for j in range(p.count):
                data += tag(p.first + j, WIRE_FIXED64)
                value_at[p.index + j] = np.arange(len(data), len(data) + 8)
                data += bytes(8)
        else:
            stamp_at.append(list(range(len(data), len(data) + p.size)))
            data += bytes(p.size)
    if (value_at < 0).any():
        raise ValueError("a value slot has no place in the message")
    return Template(
        data=np.frombuffer(bytes(data), dtype=np.uint8),
        value_at=value_at,
        stamp_at=np.array(stamp_at, dtype=np.intp).reshape(len(stamp_at), -1),
    )


def stamp_bodies(times_ns: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """google.protobuf.Timestamp bodies (seconds = 1, nanos = 2, both always written) of a batch,
    grouped by encoded length: [(frame indices, (n, size) bytes), ...]. One small bytes object
    per frame (two varints), not per value."""
    groups: dict[int, tuple[list[int], list[bytes]]] = {}
    for i, t in enumerate(np.asarray(times_ns, dtype=np.int64).tolist()):
        if t < 0:
            raise ValueError("a timestamp before 1970 has no Foxglove encoding here")
        sec, nsec = divmod(t, 1_000_000_000)
        body = b"\x08" + varint(sec) + b"\x10" + varint(nsec)
        rows, bodies = groups.setdefault(len(body), ([], []))
        rows.append(i)
        bodies.append(body)
    return [
        (np.array(rows, dtype=np.intp),
         np.frombuffer(b"".join(bodies), dtype=np.uint8).reshape(len(rows), size))
        for size, (rows, bodies) in groups.items()
    ]

"""Shared helpers for the receiver tests: frames from the synthesiser, Calc packets, senders."""

from __future__ import annotations

import socket

import numpy as np

from mocapstream.codecs import calc
from mocapstream.record import FRAME_DTYPE
from mocapstream.synth import generate

RECV_FIELDS = ("recv_mono_ns", "recv_wall_ns")


def make_frames(n: int, *, avatar: int = 0, start: int = 0, seed: int = 0) -> np.ndarray:
    return generate(n, 240.0, seed=seed, avatar=avatar, start_frame=start)


def packets(frames: np.ndarray) -> list[bytes]:
    return [calc.encode(f) for f in frames]


def assert_frames_equal(got: np.ndarray, sent: np.ndarray) -> None:
    """Every field but the receive stamps equal (NaN equals NaN)."""
    assert got.dtype == FRAME_DTYPE
    assert len(got) == len(sent), (len(got), len(sent))
    for name in FRAME_DTYPE.names:
        if name in RECV_FIELDS:
            continue
        a, b = got[name], sent[name]
        if a.dtype.kind == "f":
            assert np.array_equal(a, b, equal_nan=True), name
        else:
            assert np.array_equal(a, b), name


class Sender:
    """A plain blocking UDP socket that sends raw bytes to the receiver."""

    def __init__(self, address: tuple[str, int], family: int = socket.AF_INET) -> None:
        self.address = address
        self.sock = socket.socket(family, socket.SOCK_DGRAM)

    def send(self, *datagrams: bytes) -> None:
        for d in datagrams:
            self.sock.sendto(d, self.address)

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> Sender:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def with_frame_numbers(frames: np.ndarray, numbers: list[int]) -> np.ndarray:
    out = np.repeat(frames[:1], len(numbers)) if len(frames) < len(numbers) else frames.copy()
    out = out[: len(numbers)].copy()
    out["frame"] = numbers
    return out

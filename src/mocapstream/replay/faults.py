"""Seeded fault injection, counted exactly, so a test can compare a receiver's counters with it.

Each packet gets at most one fault, chosen by one uniform draw against the cumulative
probabilities (drop, duplicate, reorder, truncate, corrupt), so the counts never overlap: a
dropped packet is not also counted as corrupted. What each fault looks like on the wire:

- drop: the packet is not sent (the receiver sees a frame-number gap).
- duplicate: the packet is sent twice in a row.
- reorder: the packet is held back and sent right after the same avatar's next packet (which
  itself goes out unfaulted). A packet still held when the stream ends is sent then, in order,
  and not counted.
- truncate: only the first ``k`` bytes are sent, ``1 <= k < len`` (a malformed packet).
- corrupt: the start token (binary formats) or the first character (BVH string) is overwritten,
  so that the packet is malformed in a way any decoder detects (a damaged float would not be).
- restart: every ``restart_every`` frames of an avatar's stream the frame counter starts again at
  0, as when the sender restarts (applied before encoding; the others work on the bytes).

PROTECTED frames get no fault, because no receiver could count it: an avatar's first and last
frame (a loss there is no gap), and the frames on either side of a counter restart (a loss or a
reorder there looks like part of the restart). With those excluded, a receiver's gaps equal
dropped + truncated + corrupted, its duplicates and reorders the injected ones, exactly. (When
a run ends by ``duration`` or by being stopped, its last frame may still carry a fault.)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

FAULT_KINDS = ("dropped", "duplicated", "reordered", "truncated", "corrupted", "restarts")


@dataclass(frozen=True)
class FaultConfig:
    """Probabilities per packet (each 0..1, together at most 1), a restart period, the seed."""

    drop: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    truncate: float = 0.0
    corrupt: float = 0.0
    restart_every: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        probs = self.probabilities()
        names = ("drop", "duplicate", "reorder", "truncate", "corrupt")
        for name, p in zip(names, probs, strict=True):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"fault probability {name}={p!r} is not between 0 and 1")
        if sum(probs) > 1.0 + 1e-12:
            raise ValueError(
                f"fault probabilities add up to {sum(probs):g}; at most one fault applies per "
                "packet, so together they must not exceed 1"
            )
        if self.restart_every is not None and self.restart_every < 1:
            raise ValueError(f"restart_every must be at least 1, got {self.restart_every!r}")

    def probabilities(self) -> tuple[float, float, float, float, float]:
        return (self.drop, self.duplicate, self.reorder, self.truncate, self.corrupt)

    @property
    def active(self) -> bool:
        return sum(self.probabilities()) > 0 or self.restart_every is not None

    def as_dict(self) -> dict:
        return asdict(self)


class FrameNumbering:
    """Wire frame numbers per avatar: the capture's own, restarted at 0 every ``restart_every``."""

    def __init__(self, restart_every: int | None = None) -> None:
        self.restart_every = restart_every
        self.restarts = 0
        self.restarted = False  # whether the last ``number`` call restarted the counter
        self._count: dict[int, int] = {}
        self._offset: dict[int, int] = {}

    def number(self, avatar: int, frame: int) -> int:
        n = self._count.get(avatar, 0)
        self.restarted = self.restart_every is not None and n > 0 and n % self.restart_every == 0
        if self.restarted:
            self._offset[avatar] = frame
            self.restarts += 1
        self._count[avatar] = n + 1
        return frame - self._offset.get(avatar, 0)

    def before_restart(self, avatar: int) -> bool:
        """Whether the next frame of ``avatar`` restarts the counter."""
        every = self.restart_every
        return every is not None and self._count.get(avatar, 0) % every == 0


class FaultInjector:
    """Applies a ``FaultConfig`` to a stream of packets; ``counts`` says what it did."""

    _KINDS = ("dropped", "duplicated", "reordered", "truncated", "corrupted")

    def __init__(self, config: FaultConfig, corrupt: Callable[[bytes], bytes]) -> None:
        self.config = config
        self._corrupt = corrupt
        self._rng = np.random.default_rng(config.seed)
        self._edges = np.cumsum(config.probabilities())
        self._any = bool(self._edges[-1] > 0)
        self._held: dict[int, bytes] = {}
        self.counts = dict.fromkeys(self._KINDS, 0)

    def apply(self, avatar: int, packet: bytes, faultable: bool = True) -> list[bytes]:
        """The packets to put on the wire now, in order, for this packet of ``avatar``.

        ``faultable`` False sends the packet as it is, without a draw: the server passes it
        for frames whose fault no receiver could see (see ``PROTECTED``).
        """
        held = self._held.pop(avatar, None)
        if held is not None:
            return [packet, held]  # the packet after a reordered one goes out unfaulted
        if not self._any or not faultable:
            return [packet]
        u = self._rng.random()
        kind = int(np.searchsorted(self._edges, u, side="right"))
        if kind == 0:
            self.counts["dropped"] += 1
            return []
        if kind == 1:
            self.counts["duplicated"] += 1
            return [packet, packet]
        if kind == 2:
            self.counts["reordered"] += 1
            self._held[avatar] = packet
            return []
        if kind == 3 and len(packet) > 1:
            self.counts["truncated"] += 1
            return [packet[: int(self._rng.integers(1, len(packet)))]]
        if kind == 4:
            self.counts["corrupted"] += 1
            return [self._corrupt(packet)]
        return [packet]  # a truncate draw on a 1-byte packet

    def flush(self) -> list[bytes]:
        """Packets still held back at the end of the stream.

        Nothing follows them, so they go out in order after all: not counted as reordered.
        """
        out = list(self._held.values())
        self.counts["reordered"] -= len(out)
        self._held.clear()
        return out


__all__ = ["FAULT_KINDS", "FaultConfig", "FaultInjector", "FrameNumbering"]

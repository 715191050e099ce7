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
- restart: every ``restart_every`` frames since the avatar's last restart the frame counter
  starts again at 0, as when the sender restarts (applied before encoding; the others work on
  the bytes). A loop pass that numbers its frames again (``loop_frames="restart"``) is a restart
  too: with ``restart_every`` its counter starts at 0 and the period starts again.

PROTECTED frames get no fault, because no receiver could count it: an avatar's first and last
frame (a loss there is no gap), the frame before a restart, the restart's frame and the one
after it (a loss or a reorder there looks like part of the restart, and a receiver tells a
restart that goes back 32 frames or less from a duplicate by the number that follows it). With
those excluded, a receiver's gaps equal dropped + truncated + corrupted, its duplicates and
reorders the injected ones, exactly (docs/RECEIVER.md, "Frame-number accounting"). (When a run
ends by ``duration`` or by being stopped, its last frame may still carry a fault.)

``FaultInjector.expected`` is what a receiver that gets every packet sent counts under that rule:
it runs the receiver's own ``FrameNumbers`` over the wire numbers of the packets that went out
intact. It differs from the injected counts only where the rule cannot see a fault or a restart
(a run cut short right after a restart, a one-frame loop pass).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from ..framenumbers import FRAME_NUMBER_MODULUS, FrameNumbers

FAULT_KINDS = ("dropped", "duplicated", "reordered", "truncated", "corrupted", "restarts")
#: The per-stream counts of a receiver that ``FaultInjector.expected`` predicts.
EXPECTED_KINDS = ("gaps", "duplicates", "reordered", "restarts")


@dataclass(frozen=True)
class FaultConfig:
    """Probabilities per packet (each 0..1, together at most 1), a restart period, a seed."""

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
        if self.restart_every is not None and self.restart_every < 2:
            raise ValueError(
                f"restart_every must be at least 2, got {self.restart_every!r} (a counter that "
                "restarts every frame sends one number again and again: duplicates to any "
                "receiver)"
            )

    def probabilities(self) -> tuple[float, float, float, float, float]:
        return (self.drop, self.duplicate, self.reorder, self.truncate, self.corrupt)

    @property
    def active(self) -> bool:
        return sum(self.probabilities()) > 0 or self.restart_every is not None

    def as_dict(self) -> dict:
        return asdict(self)


class FrameNumbering:
    """Wire frame numbers per avatar: the capture's own, restarted at 0 every ``restart_every``
    frames since the last restart (or loop wrap)."""

    def __init__(self, restart_every: int | None = None) -> None:
        self.restart_every = restart_every
        self.restarts = 0
        self.restarted = False  # whether the last ``number`` call restarted the counter
        self.protect = False  # whether the last frame numbered must go out unfaulted
        self._since: dict[int, int] = {}  # frames numbered since the last restart or wrap
        self._fresh: dict[int, bool] = {}  # whether that block began with a restart or wrap
        self._offset: dict[int, int] = {}

    def number(self, avatar: int, frame: int, wrap: bool = False) -> int:
        """The wire number of ``frame``. ``wrap``: the first frame of a loop pass that numbers
        its frames again (``loop_frames="restart"``): the capture's own numbers go out again,
        or, with ``restart_every``, the counter starts at 0 and the period starts again here."""
        every = self.restart_every
        if wrap:
            self._since[avatar] = 0
            self._fresh[avatar] = True
            self._offset[avatar] = 0 if every is None else frame
        since = self._since.get(avatar, 0)
        self.restarted = every is not None and since == every
        if self.restarted:
            self._offset[avatar] = frame
            self._fresh[avatar] = True
            self.restarts += 1
            since = 0
        since += 1
        self._since[avatar] = since
        self.protect = (since <= 2 and self._fresh.get(avatar, False)) or since == every
        return frame - self._offset.get(avatar, 0)

    def before_restart(self, avatar: int) -> bool:
        """Whether the next frame of ``avatar`` restarts the counter."""
        every = self.restart_every
        return every is not None and self._since.get(avatar, 0) % every == 0


class FaultInjector:
    """Applies a ``FaultConfig`` to a stream of packets; ``counts`` says what it did."""

    _KINDS = ("dropped", "duplicated", "reordered", "truncated", "corrupted")

    def __init__(self, config: FaultConfig, corrupt: Callable[[bytes], bytes]) -> None:
        self.config = config
        self._corrupt = corrupt
        self._rng = np.random.default_rng(config.seed)
        self._edges = np.cumsum(config.probabilities())
        self._any = bool(self._edges[-1] > 0)
        self._held: dict[int, tuple[bytes, int | None]] = {}
        self.counts = dict.fromkeys(self._KINDS, 0)
        self._expected: dict[int, FrameNumbers] = {}

    def _intact(self, avatar: int, number: int | None, times: int = 1) -> None:
        if number is None:
            return
        fn = self._expected.get(avatar)
        if fn is None:
            fn = self._expected[avatar] = FrameNumbers()
        number %= FRAME_NUMBER_MODULUS
        for _ in range(times):
            fn.note(number)

    def apply(self, avatar: int, packet: bytes, faultable: bool = True,
              number: int | None = None) -> list[bytes]:
        """The packets to put on the wire now, in order, for this packet of ``avatar``.

        ``faultable`` False sends the packet as it is, without a draw: the server passes it
        for frames whose fault no receiver could see (see ``PROTECTED``). ``number``, the
        packet's wire frame number, feeds ``expected``.
        """
        held = self._held.pop(avatar, None)
        if held is not None:  # the packet after a reordered one goes out unfaulted
            self._intact(avatar, number)
            self._intact(avatar, held[1])
            return [packet, held[0]]
        if not self._any or not faultable:
            self._intact(avatar, number)
            return [packet]
        u = self._rng.random()
        kind = int(np.searchsorted(self._edges, u, side="right"))
        if kind == 0:
            self.counts["dropped"] += 1
            return []
        if kind == 1:
            self.counts["duplicated"] += 1
            self._intact(avatar, number, 2)
            return [packet, packet]
        if kind == 2:
            self.counts["reordered"] += 1
            self._held[avatar] = (packet, number)
            return []
        if kind == 3 and len(packet) > 1:
            self.counts["truncated"] += 1
            return [packet[: int(self._rng.integers(1, len(packet)))]]
        if kind == 4:
            self.counts["corrupted"] += 1
            return [self._corrupt(packet)]
        self._intact(avatar, number)
        return [packet]  # a truncate draw on a 1-byte packet

    def flush(self) -> list[bytes]:
        """Packets still held back at the end of the stream.

        Nothing follows them, so they go out in order after all: not counted as reordered.
        """
        out = []
        for avatar, (packet, number) in self._held.items():
            self._intact(avatar, number)
            out.append(packet)
        self.counts["reordered"] -= len(out)
        self._held.clear()
        return out

    def expected(self) -> dict[str, int]:
        """What a receiver that gets every packet sent counts, summed over avatars (packets
        passed without ``number`` are not in it): gaps, duplicates, reordered, restarts."""
        out = dict.fromkeys(EXPECTED_KINDS, 0)
        for fn in list(self._expected.values()):
            for kind in EXPECTED_KINDS:
                out[kind] += getattr(fn, kind)
        return out


__all__ = ["EXPECTED_KINDS", "FAULT_KINDS", "FaultConfig", "FaultInjector", "FrameNumbering"]

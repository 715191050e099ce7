"""Loss accounting for a subscriber (sans-IO): ZeroMQ drops silently at a high-water mark, so the
only way a user learns about loss is by counting.

Two independent counts per avatar:

- ``gaps`` (with ``duplicates``, ``reordered``, ``restarts``): frames missing by the sender's frame
  numbers, whatever lost them (the network before the receiver, or ZeroMQ). Counted by
  ``mocapstream.framenumbers.FrameNumbers``, the receiver's own rule, so the subscriber's counts
  match the receiver's for the same frames: a number more than ``REORDER_WINDOW`` (32) behind the
  newest, or more than ``RESTART_JUMP`` (1,000,000) ahead, is a restart; a late frame that was
  missing is ``reordered`` and no longer a gap; numbers wrap at 2**32.
- ``dropped``: frames the publisher sent on this topic that never arrived (from the publisher's
  per-topic sequence, so it is ZeroMQ's loss only). The sequence is counted by the same
  ``FrameNumbers`` rule as frame numbers, one number per frame: a sequence more than
  ``REORDER_WINDOW`` back or more than ``RESTART_JUMP`` ahead of the expected one is a publisher
  restart, as is a new publisher id; no drop is counted for it, so a forged or corrupted ``seq``
  cannot make ``dropped`` larger than ``RESTART_JUMP`` per message.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..framenumbers import REORDER_WINDOW, RESTART_JUMP, FrameNumbers


@dataclass
class AvatarCounts:
    name: str = ""
    received: int = 0
    messages: int = 0
    dropped: int = 0
    numbers: FrameNumbers = field(default_factory=FrameNumbers, repr=False)
    #: the publisher's per-topic sequence, one number per frame, under the frame-number rule
    sequence: FrameNumbers = field(default_factory=FrameNumbers, repr=False)
    _pub: int | None = field(default=None, repr=False)

    @property
    def gaps(self) -> int:
        return self.numbers.gaps

    @property
    def duplicates(self) -> int:
        return self.numbers.duplicates

    @property
    def reordered(self) -> int:
        return self.numbers.reordered

    @property
    def restarts(self) -> int:
        return self.numbers.restarts

    @property
    def last_frame(self) -> int | None:
        return self.numbers.last_frame

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "received": self.received,
            "messages": self.messages,
            "gaps": self.gaps,
            "dropped": self.dropped,
            "duplicates": self.duplicates,
            "reordered": self.reordered,
            "restarts": self.restarts,
            "last_frame": self.last_frame,
        }


class GapCounter:
    """Feed it every message's frames in arrival order; ``as_dict()`` is JSON-able."""

    def __init__(self) -> None:
        self.avatars: dict[int, AvatarCounts] = {}
        self.malformed: dict[str, int] = {}

    def count_malformed(self, kind: str) -> None:
        self.malformed[kind] = self.malformed.get(kind, 0) + 1

    def feed(
        self, avatar: int, frames: np.ndarray, *, name: str = "", pub: int = 0, seq: int = -1
    ) -> None:
        c = self.avatars.get(avatar)
        if c is None:
            c = self.avatars[avatar] = AvatarCounts()
        if name:
            c.name = name
        n = len(frames)
        c.messages += 1
        c.received += n
        if seq >= 0 and n:
            sequence = c.sequence
            if c._pub != pub:  # first message, or another publisher / a restarted one
                c._pub = pub
                c.sequence = sequence = FrameNumbers()
            before = sequence.gaps
            sequence.note_run(seq, n)
            c.dropped += sequence.gaps - before
        if n:
            c.numbers.note_many(frames["frame"].tolist())

    def totals(self) -> dict:
        keys = ("received", "messages", "gaps", "dropped", "duplicates", "reordered", "restarts")
        out = {k: sum(getattr(c, k) for c in self.avatars.values()) for k in keys}
        out["malformed"] = sum(self.malformed.values())
        return out

    def as_dict(self) -> dict:
        return {
            **self.totals(),
            "malformed_by_kind": dict(self.malformed),
            "avatars": {str(a): c.as_dict() for a, c in sorted(self.avatars.items())},
        }


__all__ = ["REORDER_WINDOW", "RESTART_JUMP", "AvatarCounts", "GapCounter"]

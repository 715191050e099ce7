"""The replay's pure core: captures in, numbered and faulted packet ticks out.

No threads, sockets, clocks or asyncio: a test drives it with a ``for`` loop and gets exactly
the bytes, frame numbers and counts a receiver would. A tick is one frame per performer still
playing, due ``offset_ns`` after the first (``i / (rate * speed)``); the shell
(``server.ReplayServer``) waits for that time and writes the packets.

Two stages, so that the shell can plan ahead (in a thread) and fault and count only what it
sends:

- ``plan()`` reads each source's batches, numbers the frames and encodes them (chunks of
  ``chunk`` frames through the ``Packetizer``): ``Planned`` ticks;
- ``apply(planned)`` applies the seeded faults and counts what goes out: a ``Tick``.

Iterating a ``ReplayTicks`` does both; ``flush()`` at the end gives the packets a reorder still
holds. Counts are of ticks applied, never of ticks only planned.

Frame numbers on the wire are the capture's own; records without any (a negative ``frame``) are
numbered by their position in the capture, so a replayed stream is always numbered. With
``loop`` they keep increasing across loops (``loop_frames="continue"``); ``"restart"`` sends
each pass with the capture's numbers again, which a receiver counts as one restart per loop;
with ``restart_every`` as well such a loop restarts the counter at 0 like every other restart.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from ..codecs.registry import skeleton_for
from ..framenumbers import OrderNumbers
from .faults import FAULT_KINDS, FaultConfig, FaultInjector, FrameNumbering
from .packets import Packetizer, renumber_poses
from .seek import StartRule, at_start, first_position
from .sources import BATCH_FRAMES, Source, open_sources

#: Frames per encoder call while paced (small: an encode fits between two sends).
CHUNK_TICKS = 16
#: At max speed nothing waits for a deadline: bigger batches amortise numpy's per-call cost.
MAX_SPEED_CHUNK = 256
#: Per-frame flags from planning to faulting.
F_FAULTABLE, F_RESTART, F_LOOP = 1, 2, 4


class Planned:
    """One tick before faults: per performer ``(avatar, packet, flags, wire number)``."""

    __slots__ = ("frames",)

    def __init__(self, frames: list[tuple[int, bytes, int, int]]) -> None:
        self.frames = frames


class Tick:
    """One tick as it goes out: ``index`` (from 0), ``offset_ns`` after the first tick, the
    ``packets`` in wire order (faults applied: a dropped frame has none, a duplicate two),
    and ``played``, the ``(avatar, wire number)`` of each frame it plays."""

    __slots__ = ("index", "offset_ns", "packets", "played")

    def __init__(self, index: int, offset_ns: int, packets: list[bytes],
                 played: list[tuple[int, int]]) -> None:
        self.index = index
        self.offset_ns = offset_ns
        self.packets = packets
        self.played = played

    @property
    def offset_s(self) -> float:
        return self.offset_ns / 1e9

    def __repr__(self) -> str:
        return (f"Tick({self.index}, {self.offset_s:.6f} s, {len(self.packets)} packets, "
                f"played={self.played})")


class ReplayTicks:
    """Numbered, encoded, faulted ticks of one replay, and the counts of what they hold.

    ``sources``: ``sources.Source`` objects or FRAME_DTYPE arrays (one performer each, avatar
    ``k`` for the ``k``-th); ``packetizers`` one per source (or one ``Packetizer`` for all).
    ``rate_hz * speed`` paces the ticks. ``start`` is the first frame number to send (BVH
    files: position), ``frames`` how many per performer, ``duration`` seconds of schedule
    (ticks due at or after it are not planned). ``start_rules`` per source from
    ``seek.seek`` (a start time). ``chunk``: frames per encoder call.
    """

    def __init__(
        self,
        sources: Sequence[Source | np.ndarray],
        packetizers: Packetizer | Sequence[Packetizer],
        *,
        rate_hz: float,
        speed: float = 1.0,
        loop: bool = False,
        loop_frames: str = "continue",
        start: int | None = None,
        frames: int | None = None,
        duration: float | None = None,
        faults: FaultConfig | None = None,
        start_rules: Sequence[StartRule | None] | None = None,
        chunk: int = CHUNK_TICKS,
    ) -> None:
        if not rate_hz > 0 or not speed > 0:
            raise ValueError(f"rate and speed must be positive, got {rate_hz!r}, {speed!r}")
        if loop_frames not in ("continue", "restart"):
            raise ValueError(f"loop_frames must be 'continue' or 'restart', got {loop_frames!r}")
        self.sources = [_as_source(s) for s in sources]
        if isinstance(packetizers, Packetizer):
            packetizers = [packetizers] * len(self.sources)
        self.packetizers = list(packetizers)
        self.period_ns = 1e9 / (float(rate_hz) * float(speed))
        self.loop = bool(loop)
        self.loop_frames = loop_frames
        self.start = start
        self.limit = frames
        self.duration = duration
        self.faults = faults or FaultConfig()
        self.start_rules = list(start_rules) if start_rules else [None] * len(self.sources)
        self.chunk = int(chunk)
        self.numbering = FrameNumbering(self.faults.restart_every)
        self.injector = FaultInjector(self.faults, self.packetizers[0].corrupt)
        #: ticks applied, frames played in them, loops (avatar 0's), restarts (all avatars)
        self.ticks = 0
        self.frames_played = 0
        self.loops = 0
        self.restarts = 0
        #: why planning stopped: None (not yet), "end of capture" or "duration"
        self.ended: str | None = None

    # --- the two stages --------------------------------------------------------------------

    def offset_ns(self, i: int) -> int:
        """Nanoseconds after the first tick at which tick ``i`` is due."""
        return round(i * self.period_ns)

    def plan(self) -> Iterator[Planned]:
        """Planned ticks, in order: one frame per performer still playing (performers whose
        captures are longer than the others' go on alone). Stops at the end of the captures
        or at ``duration`` (``ended`` says which); a reader's error further on propagates
        after the frames read before it."""
        gens = [self._source_frames(k, s) for k, s in enumerate(self.sources)]
        pending: list[deque] = [deque() for _ in gens]
        live = list(range(len(gens)))
        i = 0
        try:
            while live:
                for k in list(live):
                    if not pending[k]:
                        try:
                            pending[k].extend(next(gens[k]))
                        except StopIteration:
                            live.remove(k)
                n = min((len(pending[k]) for k in live), default=0)
                for _ in range(n):
                    if self.duration is not None and i * self.period_ns / 1e9 >= self.duration:
                        self.ended = "duration"
                        return
                    yield Planned([pending[k].popleft() for k in live])
                    i += 1
            self.ended = "end of capture"
        finally:
            for g in gens:
                g.close()

    def apply(self, planned: Planned) -> Tick:
        """Fault and count one planned tick: the next ``Tick``."""
        inject = self.injector.apply
        packets: list[bytes] = []
        played = []
        for avatar, packet, flags, number in planned.frames:
            if flags & F_RESTART:
                self.restarts += 1
            if flags & F_LOOP and avatar == 0:
                self.loops += 1
            packets.extend(inject(avatar, packet, bool(flags & F_FAULTABLE), number))
            played.append((avatar, number))
        self.frames_played += len(played)
        i = self.ticks
        self.ticks = i + 1
        return Tick(i, round(i * self.period_ns), packets, played)

    def __iter__(self) -> Iterator[Tick]:
        for planned in self.plan():
            yield self.apply(planned)

    def flush(self) -> list[bytes]:
        """Packets a reorder still holds at the end: they go out then, in order."""
        return self.injector.flush()

    # --- counts ----------------------------------------------------------------------------

    def fault_counts(self) -> dict[str, int]:
        """Faults injected into the ticks applied so far (``FAULT_KINDS``)."""
        counts = dict.fromkeys(FAULT_KINDS, 0)
        counts.update(self.injector.counts)
        counts["restarts"] = self.restarts
        return counts

    def frames_intact(self) -> int:
        """Frames played that went out whole (played minus dropped, truncated, corrupted)."""
        c = self.injector.counts
        return self.frames_played - c["dropped"] - c["truncated"] - c["corrupted"]

    def expected(self) -> dict[str, int]:
        """What a receiver that gets every packet counts (docs/RECEIVER.md's rule)."""
        return self.injector.expected()

    # --- per source: batches -> numbered, encoded frames -----------------------------------

    def _number(self, k: int, frames: list[int], offset: int, first_protected: bool,
                new_pass: bool) -> tuple[list[int], list[int]]:
        """Wire frame numbers and each frame's flags: F_FAULTABLE unless faults.PROTECTED,
        F_RESTART where the counter restarts, F_LOOP on a loop's first frame."""
        num = self.numbering
        nums, flags = [], []
        wrap = new_pass and self.loop_frames == "restart"
        for f in frames:
            nums.append(num.number(k, f + offset, wrap))
            protected = first_protected or num.protect
            flags.append((0 if protected else F_FAULTABLE) | (F_RESTART if num.restarted else 0)
                         | (F_LOOP if new_pass else 0))
            first_protected = new_pass = wrap = False
        return nums, flags

    def _source_frames(self, k: int, src: Source) -> Iterator[list]:
        """Chunks of frames; the last frame of each pass is held back one chunk so that it can
        be marked unfaultable (the end of the stream, or a loop restart)."""
        held: list | None = None
        try:
            for chunk, pass_end in self._pass_frames(k, src):
                if pass_end:
                    if held:
                        a, p, f, n = held[-1]
                        held[-1] = (a, p, f & ~F_FAULTABLE, n)
                    continue
                if held is not None:
                    yield held
                held = chunk
        except Exception:
            if held is not None:  # a bad line further on: what came before it still goes out
                yield held
            raise
        if held is not None:
            yield held

    def _pass_frames(self, k: int, src: Source) -> Iterator[tuple[list, bool]]:
        pk = self.packetizers[k]
        chunk, start, limit = self.chunk, self.start, self.limit
        rule = self.start_rules[k]
        emitted = offset = 0
        if limit == 0:
            return
        fresh = new_pass = False
        while True:
            first = last = None
            pose_pos = src.take_skipped()
            pos = pose_pos
            order = OrderNumbers()  # records without frame numbers: numbered by position
            for batch in src.batches():
                if src.kind == "records":
                    batch = order.fill(batch)
                    n_read = len(batch)
                    batch = at_start(rule, batch, pos)
                    pos += n_read
                    if start is not None:
                        batch = batch[batch["frame"] >= start]
                    if not len(batch):
                        continue
                    if first is None:
                        first = int(batch["frame"][0])
                    last = int(batch["frame"][-1])
                    if limit is not None:
                        batch = batch[: limit - emitted]
                    batch = batch.copy()
                    batch["avatar"] = k
                    nums, flags = self._number(k, batch["frame"].tolist(), offset,
                                               emitted == 0 or fresh, new_pass)
                    fresh = new_pass = False
                    batch["frame"] = nums
                    encode = pk.records
                else:
                    # POSE_DTYPE batch, numbered by its position in the file
                    pos0 = pose_pos
                    pose_pos += len(batch)
                    begin = max(start or 0, first_position(rule)) - pos0
                    if begin >= len(batch):
                        continue
                    batch = batch[max(begin, 0):]
                    positions = range(pos0 + max(begin, 0), pos0 + max(begin, 0) + len(batch))
                    if first is None:
                        first = positions[0]
                    last = positions[-1]
                    if limit is not None:
                        batch = batch[: limit - emitted]
                        positions = positions[: limit - emitted]
                    nums, flags = self._number(k, list(positions), offset,
                                               emitted == 0 or fresh, new_pass)
                    fresh = new_pass = False
                    batch = renumber_poses(batch, k, nums)
                    encode = pk.poses
                for i in range(0, len(batch), chunk):
                    packets = encode(batch[i : i + chunk])
                    yield list(zip([k] * len(packets), packets, flags[i : i + chunk],
                                   nums[i : i + chunk], strict=True)), False
                emitted += len(batch)
                if limit is not None and emitted >= limit:
                    yield [], True
                    return
            yield [], True
            if first is None or not self.loop:
                return
            fresh = self.loop_frames == "restart"  # the new pass's first frame restarts
            new_pass = True
            if self.loop_frames == "continue":
                offset += last - first + 1


def _as_source(s: Source | np.ndarray) -> Source:
    if isinstance(s, np.ndarray):
        (src,) = open_sources(s, batch_frames=BATCH_FRAMES)
        return src
    return s


def replay_ticks(captures: np.ndarray | Sequence[np.ndarray], format: str = "calc",
                 **options: Any) -> ReplayTicks:
    """``ReplayTicks`` of FRAME_DTYPE arrays (one performer each) in ``format``, for tests and
    scripts: ``list(replay_ticks(generate(10), rate_hz=60))``."""
    arrays = [captures] if isinstance(captures, np.ndarray) else list(captures)
    pks = [Packetizer(format, skeleton=skeleton_for(format)) for _ in arrays]
    return ReplayTicks(arrays, pks, **options)


__all__ = ["CHUNK_TICKS", "F_FAULTABLE", "F_LOOP", "F_RESTART", "MAX_SPEED_CHUNK",
           "Planned", "ReplayTicks", "Tick", "replay_ticks"]

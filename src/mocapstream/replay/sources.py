"""Captures to replay, read in batches so that sending starts at once and memory stays bounded.

A source yields batches: FRAME_DTYPE arrays (CSV, MCAP, arrays) or POSE_DTYPE arrays (BVH
motion files, which hold joint rotations only). Files are opened with ``open_capture`` (the
kinds table decides what a file is; the reader says its rate, avatars and skeleton). Opening
a source reads and checks its header and first batch, so a capture that does not parse fails
before anything is sent, with the reader's own message; a bad line further on surfaces when
the stream reaches it. CSV files are parsed in a child process (``reader_child``; text parsing
is the one slow, GIL-holding step), the others in the replay's planning thread (``planahead``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..capture.kinds import CaptureError
from ..capture.kinds import capture_kind as _capture_kind
from ..capture.open import open_capture
from ..capture.rate import RATE_SAMPLE, infer_rate
from ..record import as_frames

#: Rate used when neither an option nor the capture says: Axis Studio's common broadcast rate.
DEFAULT_RATE_HZ = 60.0
#: Rows per batch read from a file: the first is ready at once, and parsing one holds the GIL
#: (which the sender thread needs at its deadlines) for a couple of milliseconds at most.
BATCH_FRAMES = 32
#: Read CSV files in a child process (``reader_child``) rather than a thread of this one.
CHILD_READER = True


class _NoChild(Exception):
    pass


Batch = Any  # np.ndarray of FRAME_DTYPE or of POSE_DTYPE


@dataclass
class Source:
    """One capture: ``kind`` "records" or "poses", its rate if it says, and its batches."""

    name: str
    kind: str
    rate_hz: float | None
    rate_origin: str | None
    opener: Callable[[], Iterator[Batch]]
    first: Batch | None = None
    rest: Iterator[Batch] | None = None
    info: dict = field(default_factory=dict)
    current: Any = None  # the iterator of the pass in progress
    reader: Any = None  # what reads the file (``rows_read``): a CsvReader or a ChildReader
    closer: Callable[[], None] | None = None
    skipped: int = 0  # frames before ``first`` already passed over (a start time was sought)
    path: Path | None = None
    avatar: int | None = None  # the avatar read from a multi-avatar recording
    capture: Any = None  # the reader ``open_capture`` gave (None for an array)

    def resume_at(self, batch: Batch, rest: Iterator[Batch], skipped: int) -> None:
        """The next pass starts with ``batch`` then ``rest`` (a start time was sought there);
        ``skipped`` frames were passed over before it."""
        self.first, self.rest, self.skipped = batch, rest, skipped

    def take_skipped(self) -> int:
        """Frames the pass about to start has already passed over (only its first pass)."""
        n, self.skipped = self.skipped, 0
        return n

    def batches(self) -> Iterator[Batch]:
        """The capture from its start; the first call reuses the batch read while opening."""
        if self.rest is not None:
            first, rest = self.first, self.rest
            self.first = self.rest = None
            self.current = rest
            if self.reader is None:
                self.reader = rest
            if first is not None:
                yield first
            yield from rest
        else:
            self.current = self.opener()
            if self.closer is None:  # a child reader stays the reader across passes
                self.reader = self.current
            yield from self.current

    def close(self) -> None:
        rest, self.rest, self.first = self.rest, None, None
        for it in (rest, self.current):
            close = getattr(it, "close", None)
            if close is not None:
                close()
        if self.closer is not None:
            closer, self.closer = self.closer, None
            closer()
        if self.capture is not None:
            self.capture.close()


def capture_kind(path: Path) -> str:
    """``csv``, ``mcap`` or ``bvh`` by the file's name (the kinds table of ``capture.kinds``);
    ``CaptureError`` for anything else."""
    return _capture_kind(path).name


def _array_batches(frames: np.ndarray, size: int) -> Iterator[np.ndarray]:
    for i in range(0, len(frames), size):
        yield frames[i : i + size]


def _recording_pass(reader: Any, size: int, damage: dict | None) -> Iterator[np.ndarray]:
    """A pass over a capture's records; an MCAP's damaged chunks (``skip_damaged``) go into
    ``damage`` by (path, offset) when the pass ends."""
    it = reader.frames(size)
    try:
        yield from it
    finally:
        it.close()
        if damage is not None:
            for d in getattr(reader, "damage", ()):
                damage[(str(reader.path), d.offset)] = d


def open_sources(capture: str | os.PathLike | np.ndarray, *, batch_frames: int = BATCH_FRAMES,
                 child: bool | None = None, damage: dict | None = None,
                 bvh_skeleton: Any = None, bvh_rotation_order: str | None = None) -> list[Source]:
    """The performers in one capture: one, except for a recording (MCAP, Parquet, array) that holds
    several avatars, which becomes one source per avatar (ascending), each reading its own.
    ``damage``: skip damaged MCAP chunks and record them there by (path, offset).
    ``bvh_skeleton`` / ``bvh_rotation_order``: what a BVH file must state (None: whatever it
    states); a contradiction raises ``BvhSettingsError``."""
    if isinstance(capture, np.ndarray):
        frames = as_frames(capture)
        avatars = np.unique(frames["avatar"]) if len(frames) else []
        if len(avatars) > 1:
            return [_array_source(frames[frames["avatar"] == a], batch_frames,
                                  f"array avatar {a}") for a in avatars.tolist()]
    src = open_source(capture, batch_frames=batch_frames, child=child, damage=damage,
                      bvh_skeleton=bvh_skeleton, bvh_rotation_order=bvh_rotation_order)
    if src.capture is None or len(src.capture.avatars) < 2:
        return [src]
    path, avatars, kind = Path(capture), src.capture.avatars, src.capture.kind
    src.close()
    out = []
    for a in avatars:  # each avatar read by the kind that holds them (MCAP, a Parquet file)
        options = {"skip_damaged": damage is not None} if kind == "mcap" else {}
        reader = open_capture(path, kind=kind, avatar=a, **options)
        it = _recording_pass(reader, batch_frames, damage)
        first = next(it, None)
        if first is None:  # pragma: no cover - the avatar was in the sample
            reader.close()
            continue
        meta = reader.metadata
        out.append(Source(f"{path} avatar {a}", "records", reader.rate_hz, reader.rate_origin,
                          lambda r=reader: _recording_pass(r, batch_frames, damage),
                          first=first, rest=it, path=path, avatar=a, capture=reader,
                          info={"avatar_name": meta.get("avatar_names", {}).get(a, ""),
                                "skeleton": meta["skeleton"]}))
    return out


def _array_source(frames: np.ndarray, batch_frames: int, name: str = "array") -> Source:
    src = Source(name, "records", infer_rate(frames), None,
                 lambda: _array_batches(frames, batch_frames))
    if src.rate_hz is not None:
        src.rate_origin = "recv times"
    src.info["frames"] = len(frames)
    return src


def _child_csv_source(reader: Any, batch_frames: int) -> Source:
    """A CSV read by a child process (``reader_child``): same batches, same errors, and the
    parsing runs on another core instead of holding this process's GIL."""
    from .reader_child import ChildReader

    path = reader.path
    try:
        child = ChildReader("csv", path, batch_frames)
    except OSError as exc:
        raise _NoChild(str(exc)) from None
    try:
        it = child.pass_batches()
        first = next(it, None)
        if first is None:
            raise CaptureError(f"{path}: the capture holds no frames")
    except BaseException:
        child.close()
        raise

    def opener() -> Iterator[np.ndarray]:
        child.again()
        return child.pass_batches()

    def close() -> None:
        child.close()
        reader.close()

    src = Source(str(path), "records", reader.rate_hz, reader.rate_origin, opener, first=first,
                 rest=it, reader=child, closer=close, path=path, capture=reader)
    src.info["skeleton"] = reader.metadata["skeleton"]
    return src


def open_source(capture: str | os.PathLike | np.ndarray, *, batch_frames: int = BATCH_FRAMES,
                child: bool | None = None, damage: dict | None = None,
                bvh_skeleton: Any = None, bvh_rotation_order: str | None = None) -> Source:
    """Open and check one capture (reads its first batch). Raises the reader's error."""
    if isinstance(capture, np.ndarray):
        frames = as_frames(capture)
        if len(frames) == 0:
            raise CaptureError("the capture array holds no frames")
        return _array_source(frames, batch_frames)

    path = Path(capture)
    kind = capture_kind(path)  # by its name: replay takes no renamed file
    if kind == "bvh":
        reader = open_capture(path, kind=kind, skeleton=bvh_skeleton,
                              rotation_order=bvh_rotation_order)  # refuses contradictions
        try:
            poses = reader.poses(batch_frames)
            first = next(poses, None)  # reads the first frames: a bad one fails here
            if first is None or not len(first):
                raise CaptureError(f"{path}: the BVH file holds no frames")
        except BaseException:
            reader.close()
            raise
        meta = reader.metadata
        src = Source(str(path), "poses", reader.rate_hz, reader.rate_origin,
                     lambda: reader.poses(batch_frames), first=first, rest=poses,
                     capture=reader)
        src.info.update(frames=meta["frames"], frame_time=meta["frame_time_s"],
                        skeleton=meta["skeleton"], rotation_order=meta["rotation_order"])
        return src

    options = {"skip_damaged": damage is not None} if kind == "mcap" else {}
    reader = open_capture(path, kind=kind, **options)
    try:
        if kind == "csv" and (CHILD_READER if child is None else child):
            try:
                return _child_csv_source(reader, batch_frames)
            except _NoChild:
                pass  # no interpreter to start (a frozen app): read in this process
        if kind == "csv":
            def opener() -> Iterator[np.ndarray]:
                return reader.frames(batch_frames)
        else:
            def opener() -> Iterator[np.ndarray]:
                return _recording_pass(reader, batch_frames, damage)
        it = opener()
        first = None
        for batch in it:
            batch = as_frames(batch)
            if len(batch):
                first = batch
                break
        if first is None:
            raise CaptureError(f"{path}: the capture holds no frames")
        src = Source(str(path), "records", reader.rate_hz, reader.rate_origin, opener,
                     first=first, rest=it, path=path, capture=reader)
    except BaseException:
        reader.close()
        raise
    meta = reader.metadata
    if "avatar_names" in meta:  # the recorded avatar name goes out again (unless one is given)
        src.info["avatar_name"] = meta["avatar_names"].get(int(first["avatar"][0]), "")
    src.info["skeleton"] = meta["skeleton"]
    return src


def count_frames(src: Source) -> int | None:
    """How many frames a source holds, for a progress line: an array's or a BVH file's own
    count, an MCAP's summary statistics (no frame is read), a CSV's lines (read, not parsed);
    None when it cannot be told."""
    if "frames" in src.info:
        return int(src.info["frames"])
    if src.capture is None:
        return None
    try:
        return src.capture.count()
    except Exception:  # a progress total is a nicety: any failure leaves it unknown
        return None


__all__ = ["BATCH_FRAMES", "DEFAULT_RATE_HZ", "RATE_SAMPLE", "CaptureError", "Source",
           "capture_kind", "count_frames", "infer_rate", "open_source", "open_sources"]

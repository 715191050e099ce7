"""Captures to replay, read in batches so that sending starts at once and memory stays bounded.

A source yields batches: FRAME_DTYPE arrays (CSV, MCAP, arrays) or lists of BVH ``Pose`` (BVH
motion files, which hold joint rotations only). Opening a source reads and checks its header and
first batch, so a capture that does not parse fails before anything is sent, with the reader's
own message; a bad line further on surfaces when the stream reaches it. CSV files are parsed in
a child process (``reader_child``; text parsing is the one slow, GIL-holding step), the others
in the server's producer thread.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import MocapstreamError
from ..record import as_frames

#: Rate used when neither an option nor the capture says: Axis Studio's common broadcast rate.
DEFAULT_RATE_HZ = 60.0
#: Rows per batch read from a file: the first is ready at once, and parsing one holds the GIL
#: (which the sender thread needs at its deadlines) for a couple of milliseconds at most.
BATCH_FRAMES = 32
#: Read CSV files in a child process (``reader_child``) rather than a thread of this one.
CHILD_READER = True
#: Rates this close (relative) to a whole number of Hz are taken as that number.
_SNAP = 0.005
#: Longest window of frames in ``infer_rate`` (about 1 s at 240 Hz, 2 s at 125 Hz): longer
#: than the bursts of a loaded receiver, a quarter of ``RATE_SAMPLE``.
_SPAN = 256
#: Frames of an MCAP whose receive times give its rate.
RATE_SAMPLE = 1024


class CaptureError(MocapstreamError, ValueError):
    """A capture that cannot be replayed (unknown kind, empty, wrong format for its content)."""


class _NoChild(Exception):
    pass


Batch = Any  # np.ndarray of FRAME_DTYPE, or list[Pose]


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


def infer_rate(frames: np.ndarray) -> float | None:
    """Rate from recorded receive times, or None without them.

    The median, over windows of ``k`` frames (a quarter of the sample, at most ``_SPAN``), of
    frame steps per receive time: the steps of the frame numbers, or, where those say nothing
    (negative, or never a step forward: a stream without frame numbers), one per frame
    received. Windows, so that jitter and a loaded receiver's bursts (frames stamped together
    when its loop wakes late) mostly cancel; a median, so that the odd pause or gap does not
    move it. ``recv_mono_ns``, else ``recv_wall_ns``. Rates within 0.5 % of a whole number of Hz
    are taken as that number.
    """
    frames = as_frames(frames)
    n = len(frames)
    if n < 2:
        return None
    for field_name in ("recv_mono_ns", "recv_wall_ns"):
        t = frames[field_name].astype(np.int64)
        if not (t == 0).any():
            break
    else:
        return None
    k = max(1, min(_SPAN, (n - 1) // 4))
    fr = frames["frame"].astype(np.int64)
    dt, df = t[k:] - t[:-k], fr[k:] - fr[:-k]
    ok = (dt > 0) & (df > 0)
    if ok.any() and not (fr < 0).any():
        period = float(np.median(dt[ok] / df[ok]))
    elif (dt > 0).any():  # frame numbers say nothing: one frame per arrival
        period = float(np.median(dt[dt > 0])) / k
    else:
        return None
    if period <= 0:
        return None
    rate = 1e9 / period
    whole = round(rate)
    return float(whole) if whole > 0 and abs(rate - whole) <= _SNAP * whole else rate


def _mcap_rate(path: Path, avatar: int | None = None) -> float | None:
    """``infer_rate`` over the first ``RATE_SAMPLE`` frames of an MCAP (of one avatar). Damaged
    chunks are left out of the sample: the replay's own read reports them (or skips them)."""
    got, size = [], 0
    it = _mcap_batches(path, 4096, avatar, damage={})
    try:
        for batch in it:
            got.append(batch)
            size += len(batch)
            if size >= RATE_SAMPLE:
                break
    finally:
        it.close()
    if not got:
        return None
    sample = np.concatenate(got)[:RATE_SAMPLE]
    if avatar is None:
        sample = sample[sample["avatar"] == sample["avatar"][0]]
    return infer_rate(sample)


def capture_skeleton(path: Path, kind: str) -> str | None:
    """The skeleton a capture's records follow, where the capture says: a CSV's header (its
    segment names), an MCAP's session metadata; None where it does not."""
    try:
        if kind == "csv":
            from ..capture.csv import CsvReader

            reader = CsvReader(path, allow_torn_tail=True)
            try:
                return reader.skeleton.name
            finally:
                reader.close()
        if kind == "mcap":
            return _session(path).get("skeleton") or None
    except Exception:  # the replay's own read reports a bad file
        return None
    return None


def _session(path: Path) -> dict:
    from ..capture.mcap import open_mcap

    cap = open_mcap(path)
    batches = cap.batches(1)
    try:
        next(batches, None)  # the session record comes first
    finally:
        batches.close()
    return cap.session


def _session_rate(path: Path) -> float | None:
    """The ``rate_hz`` an MCAP's session metadata states (``convert`` writes the rate its input
    stated there when the frames have no receive times), or None."""
    try:
        rate = float(_session(path).get("rate_hz", ""))
    except ValueError:
        return None
    return rate if rate > 0 else None


def capture_kind(path: Path) -> str:
    """``csv``, ``mcap`` or ``bvh`` by the file's name; ``CaptureError`` for anything else."""
    name = path.name.lower()
    for suffix, kind in ((".csv", "csv"), (".csv.gz", "csv"), (".mcap", "mcap"),
                         (".bvh", "bvh"), (".bvh.gz", "bvh")):
        if name.endswith(suffix):
            return kind
    raise CaptureError(
        f"{path}: unknown kind of capture (expected .csv, .csv.gz, .mcap, .bvh or .bvh.gz)"
    )


def _array_batches(frames: np.ndarray, size: int) -> Iterator[np.ndarray]:
    for i in range(0, len(frames), size):
        yield frames[i : i + size]


def _mcap_batches(path: Path, size: int, avatar: int | None = None,
                  damage: dict | None = None, names: dict | None = None) -> Iterator[np.ndarray]:
    """An MCAP capture's frames. A damaged chunk raises ``McapFormatError``; given a ``damage``
    dict, damaged chunks are skipped instead and recorded there by (path, offset). ``names``
    gets the avatar names of the channels read so far."""
    from ..capture.mcap import open_mcap

    cap = open_mcap(path)
    try:
        for item in cap.batches(size, skip_damaged=damage is not None):
            arr = as_frames(np.asarray(item))
            if avatar is not None:
                arr = arr[arr["avatar"] == avatar]
            if names is not None:
                names.update({ch.avatar: ch.name for ch in cap.channels.values()
                              if ch.avatar is not None and ch.name})
            if len(arr):
                yield arr
    finally:
        if damage is not None:
            for d in cap.damage:
                damage[(str(path), d.offset)] = d


def _pose_batches(motion: Any, size: int, skeleton: Any = None,
                  rotation_order: str | None = None) -> Iterator[list]:
    batch: list = []
    for pose in motion.to_poses(batch_size=size, skeleton=skeleton,
                                rotation_order=rotation_order):
        batch.append(pose)
        if len(batch) >= size:
            yield batch
            batch = []
    if batch:
        yield batch


def open_sources(capture: str | os.PathLike | np.ndarray, *, batch_frames: int = BATCH_FRAMES,
                 child: bool | None = None, damage: dict | None = None,
                 bvh_skeleton: Any = None, bvh_rotation_order: str | None = None) -> list[Source]:
    """The performers in one capture: one, except for a recording (MCAP, array) that holds
    several avatars, which becomes one source per avatar (ascending), each reading its own.
    ``damage``: skip damaged MCAP chunks and record them there (see ``_mcap_batches``).
    ``bvh_skeleton`` / ``bvh_rotation_order``: what a BVH file must state (None: whatever it
    states); a contradiction raises ``BvhSettingsError``."""
    src = open_source(capture, batch_frames=batch_frames, child=child, damage=damage,
                      bvh_skeleton=bvh_skeleton, bvh_rotation_order=bvh_rotation_order)
    if src.kind != "records" or isinstance(capture, np.ndarray) or src.first is None:
        if isinstance(capture, np.ndarray):
            avatars = np.unique(as_frames(capture)["avatar"])
            if len(avatars) > 1:
                frames = as_frames(capture)
                return [_array_source(frames[frames["avatar"] == a], batch_frames,
                                      f"array avatar {a}") for a in avatars.tolist()]
        return [src]
    avatars = np.unique(src.first["avatar"]).tolist()
    if len(avatars) == 1:
        return [src]
    src.close()
    path = Path(capture)
    skeleton = capture_skeleton(path, "mcap")  # the session's, once for every avatar
    out = []
    for a in avatars:
        names: dict[int, str] = {}
        it = _mcap_batches(path, batch_frames, a, damage, names)
        first = next(it)
        rate = _mcap_rate(path, a)
        out.append(Source(f"{path} avatar {a}", "records", rate, "recv times" if rate else None,
                          lambda a=a: _mcap_batches(path, batch_frames, a, damage),
                          first=first,
                          rest=it, path=path, avatar=a,
                          info={"avatar_name": names.get(a, ""),
                                "skeleton": skeleton}))
    return out


def _array_source(frames: np.ndarray, batch_frames: int, name: str = "array") -> Source:
    src = Source(name, "records", infer_rate(frames), None,
                 lambda: _array_batches(frames, batch_frames))
    if src.rate_hz is not None:
        src.rate_origin = "recv times"
    src.info["frames"] = len(frames)
    return src


def _child_csv_source(path: Path, batch_frames: int) -> Source:
    """A CSV read by a child process (``reader_child``): same batches, same errors, and the
    parsing runs on another core instead of holding this process's GIL."""
    from ..capture.csv_info import rate_from_name
    from .reader_child import ChildReader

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

    rate, origin = infer_rate(first), "recv times"
    if rate is None:
        rate, origin = rate_from_name(path), "file name"
    src = Source(str(path), "records", rate, origin if rate else None, opener, first=first,
                 rest=it, reader=child, closer=child.close, path=path)
    src.info["skeleton"] = capture_skeleton(path, "csv")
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
    kind = capture_kind(path)
    if not path.is_file():
        raise CaptureError(f"{path}: no such file")

    if kind == "bvh":
        from ..capture.bvh_file import read_bvh

        motion = read_bvh(path, load=False)  # header now, values streamed
        skel, order = motion.settings(bvh_skeleton, bvh_rotation_order)  # refuses contradictions
        frame_time = float(motion.frame_time)
        it = _pose_batches(motion, batch_frames, skel, order)
        first = next(it, None)  # reads the first frames: a bad one fails here
        if not first:
            raise CaptureError(f"{path}: the BVH file holds no frames")
        src = Source(str(path), "poses", 1.0 / frame_time if frame_time > 0 else None,
                     "BVH Frame Time" if frame_time > 0 else None,
                     lambda: _pose_batches(motion, batch_frames, skel, order), first=first,
                     rest=it)
        src.info.update(frames=motion.n_frames, frame_time=frame_time,
                        skeleton=first[0].skeleton, rotation_order=order)
        return src

    if kind == "csv" and (CHILD_READER if child is None else child):
        try:
            return _child_csv_source(path, batch_frames)
        except _NoChild:
            pass  # no interpreter to start (a frozen app): read in this process

    if kind == "csv":
        from ..capture.csv import read_csv

        def opener() -> Iterator[np.ndarray]:
            return read_csv(path, batch_size=batch_frames, allow_torn_tail=True)
    else:
        names: dict[int, str] = {}

        def opener() -> Iterator[np.ndarray]:
            return _mcap_batches(path, batch_frames, damage=damage)

    it = opener() if kind == "csv" else _mcap_batches(path, batch_frames, damage=damage,
                                                       names=names)
    first = None
    for batch in it:
        batch = as_frames(batch)
        if len(batch):
            first = batch
            break
    if first is None:
        raise CaptureError(f"{path}: the capture holds no frames")
    rate, origin = (infer_rate(first) if kind == "csv" else _mcap_rate(path)), "recv times"
    if rate is None and kind == "csv":
        from ..capture.csv_info import rate_from_name

        rate, origin = rate_from_name(path), "file name"
    if rate is None and kind == "mcap":
        rate, origin = _session_rate(path), "recorded rate"
    src = Source(str(path), "records", rate, origin if rate else None, opener,
                 first=first, rest=it, path=path)
    if kind == "mcap":  # the recorded avatar name goes out again (unless one is given)
        src.info["avatar_name"] = names.get(int(first["avatar"][0]), "")
    src.info["skeleton"] = capture_skeleton(path, kind)
    return src


def count_frames(src: Source) -> int | None:
    """How many frames a source holds, for a progress line: an array's or a BVH file's own
    count, an MCAP's summary statistics (no frame is read), a CSV's lines (read, not parsed);
    None when it cannot be told."""
    if "frames" in src.info:
        return int(src.info["frames"])
    path = src.path
    if path is None:
        return None
    try:
        if capture_kind(path) == "mcap":
            from mcap.reader import make_reader

            with open(path, "rb") as f:
                summary = make_reader(f).get_summary()
            if summary is None or summary.statistics is None:
                return None
            counts = summary.statistics.channel_message_counts
            return sum(
                n for cid, n in counts.items()
                if src.avatar is None
                or summary.channels[cid].metadata.get("avatar") == str(src.avatar)
            )
        import gzip

        opener = gzip.open if path.name.lower().endswith(".gz") else open
        lines = 0
        last = b"\n"
        with opener(path, "rb") as f:
            while block := f.read(1 << 18):  # small reads: short holds of the GIL
                lines += block.count(b"\n")
                last = block[-1:]
        return max(0, lines - 1 + (last != b"\n"))  # the header line; a last line unended
    except Exception:  # a progress total is a nicety: any failure leaves it unknown
        return None


__all__ = ["BATCH_FRAMES", "DEFAULT_RATE_HZ", "CaptureError", "Source", "count_frames",
           "infer_rate",
           "open_source", "open_sources"]

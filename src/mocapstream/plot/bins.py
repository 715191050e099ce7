"""The bounded-memory reductions a capture's plots are drawn from (docs/PLOT.md); numpy only.

A capture of any length streams through them batch by batch (FRAME_DTYPE arrays, one avatar),
and each keeps a fixed number of time bins: ``max_bins`` columns of ``width`` frames each.
``width`` starts at 1 (a capture with at most ``max_bins`` frames keeps every frame exactly)
and doubles, merging neighbouring bins in pairs, whenever the next frame would not fit; so a
reduction ends with between ``max_bins / 2`` and ``max_bins`` columns, and its arrays are the
same size for a capture of a second or of a day.

The time of the frame at position ``k`` (the k-th frame read, from 0) is ``k / rate``;
``Timing`` bins by receive time instead, from the first frame's receive time.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..framenumbers import FrameNumbers
from ..record import LOST_UNKNOWN, as_frames
from ..skeleton import N_SEGMENTS

#: Columns (time bins) a reduction keeps at most: finer than a figure's pixels, a few MB at
#: most. Even, so that bins merge in pairs.
MAX_BINS = 2000
#: Time bins of the timing panel at most, and their narrowest width: a frames-per-second value
#: needs a few frames in its bin (6 at 60 Hz).
TIMING_BINS = 500
TIMING_MIN_WIDTH_NS = 100_000_000


def _check_bins(max_bins: int) -> int:
    if max_bins < 2 or max_bins % 2:
        raise ValueError(f"max_bins must be an even number >= 2, not {max_bins}")
    return int(max_bins)


def _runs(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(start of each run of equal bin indices, its bin index) of a batch's bin indices."""
    starts = np.concatenate(([0], np.flatnonzero(np.diff(idx)) + 1))
    return starts, idx[starts]


@dataclass
class PositionBins:
    """Bins over frame positions: ``frames`` read so far, ``width`` frames a column."""

    max_bins: int = MAX_BINS
    width: int = 1
    frames: int = 0

    def __post_init__(self) -> None:
        self.max_bins = _check_bins(self.max_bins)

    @property
    def columns(self) -> int:
        """Columns holding frames: ``ceil(frames / width)``."""
        return -(-self.frames // self.width)

    def _place(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Make room for ``n`` more frames (merging bins as needed); (run starts, bins) of
        their positions for ``reduceat``."""
        while self.frames + n > self.max_bins * self.width:
            self._halve()
            self.width *= 2
        idx = (self.frames + np.arange(n, dtype=np.int64)) // self.width
        self.frames += n
        return _runs(idx)

    def _halve(self) -> None:
        raise NotImplementedError

    def centres(self) -> np.ndarray:
        """Mean position of the frames of each column (a frame's own position at width 1)."""
        first = np.arange(self.columns, dtype=np.float64) * self.width
        last = np.minimum(first + self.width, self.frames) - 1
        return (first + last) / 2


def _pairs(a: np.ndarray, how: str, empty: float | int = 0) -> None:
    """Merge neighbouring bins of ``a`` in place: bin i becomes bins 2i and 2i+1."""
    half = len(a) // 2
    if how == "sum":
        merged = a[0::2] + a[1::2]
    elif how == "fmin":
        merged = np.fmin(a[0::2], a[1::2])
    elif how == "fmax":
        merged = np.fmax(a[0::2], a[1::2])
    else:  # "first": the first frame of the pair's first bin
        merged = a[0::2].copy()
    a[:half] = merged
    a[half:] = empty


@dataclass
class LostMap(PositionBins):
    """Per column and segment: frames with Lost = 1 (``lost``) and frames whose Lost is known
    (``known``, i.e. not ``LOST_UNKNOWN``)."""

    segments: int = N_SEGMENTS
    lost: np.ndarray = field(init=False, repr=False)
    known: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        self.lost = np.zeros((self.max_bins, self.segments), np.int64)
        self.known = np.zeros((self.max_bins, self.segments), np.int64)

    def add(self, batch: np.ndarray) -> None:
        lost = batch["lost"]
        starts, bins = self._place(len(batch))
        self.lost[bins] += np.add.reduceat((lost == 1).astype(np.int64), starts, axis=0)
        self.known[bins] += np.add.reduceat((lost != LOST_UNKNOWN).astype(np.int64), starts,
                                            axis=0)

    def _halve(self) -> None:
        _pairs(self.lost, "sum")
        _pairs(self.known, "sum")

    def fractions(self) -> np.ndarray:
        """(columns, segments): the fraction of a column's known frames with Lost = 1; NaN
        where no frame of the column says (Lost unknown)."""
        n = self.columns
        lost, known = self.lost[:n], self.known[:n]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(known > 0, lost / np.maximum(known, 1), np.nan)

    def percent(self) -> np.ndarray:
        """Per segment, percent of the frames whose Lost is known with Lost = 1 (100 x
        ``record.lost_rate`` of the whole capture); NaN where every frame's Lost is unknown."""
        lost, known = self.lost.sum(axis=0), self.known.sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(known > 0, 100.0 * (lost / np.maximum(known, 1)), np.nan)


@dataclass
class Trajectories(PositionBins):
    """Per column, of each chosen joint's ``joint_posi`` (x, y, z, metres): the mean of the
    column's frames (``mean()``), and the lowest and highest value (``low``, ``high``); NaN
    values (a joint without a position) are left out."""

    joints: Sequence[int] = (0,)
    total: np.ndarray = field(init=False, repr=False)
    count: np.ndarray = field(init=False, repr=False)
    low: np.ndarray = field(init=False, repr=False)
    high: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        self.joints = tuple(int(j) for j in self.joints)
        shape = (self.max_bins, len(self.joints), 3)
        self.total = np.zeros(shape, np.float64)
        self.count = np.zeros(shape, np.int64)
        self.low = np.full(shape, np.nan)
        self.high = np.full(shape, np.nan)

    def add(self, batch: np.ndarray) -> None:
        p = batch["joint_posi"][:, list(self.joints)].astype(np.float64)
        ok = np.isfinite(p)
        starts, bins = self._place(len(batch))
        self.total[bins] += np.add.reduceat(np.where(ok, p, 0.0), starts, axis=0)
        self.count[bins] += np.add.reduceat(ok.astype(np.int64), starts, axis=0)
        self.low[bins] = np.fmin(self.low[bins], np.fmin.reduceat(p, starts, axis=0))
        self.high[bins] = np.fmax(self.high[bins], np.fmax.reduceat(p, starts, axis=0))

    def _halve(self) -> None:
        _pairs(self.total, "sum")
        _pairs(self.count, "sum")
        _pairs(self.low, "fmin", np.nan)
        _pairs(self.high, "fmax", np.nan)

    def mean(self) -> np.ndarray:
        """(columns, joints, 3) mean positions; NaN where a column has no value."""
        n = self.columns
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.count[:n] > 0, self.total[:n] / np.maximum(self.count[:n], 1),
                            np.nan)


@dataclass
class Pose:
    """One frame of the capture as the snapshot draws it."""

    position: int  # position of the frame in the capture (from 0)
    frame: int  # its frame number
    joint_posi: np.ndarray  # (segments, 3) float32
    lost: np.ndarray  # (segments,) uint8


@dataclass
class Snapshot(PositionBins):
    """The frames at the positions asked for (``targets``), and the first frame of each column
    (``key_*``: where the default, the middle, is taken from when no position is asked for)."""

    targets: Sequence[int] = ()
    segments: int = N_SEGMENTS
    poses: dict[int, Pose] = field(init=False, repr=False)
    key_posi: np.ndarray = field(init=False, repr=False)
    key_lost: np.ndarray = field(init=False, repr=False)
    key_frame: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        self.targets = tuple(sorted({int(t) for t in self.targets}))
        self.poses = {}
        self.key_posi = np.full((self.max_bins, self.segments, 3), np.nan, np.float32)
        self.key_lost = np.full((self.max_bins, self.segments), LOST_UNKNOWN, np.uint8)
        self.key_frame = np.zeros(self.max_bins, np.int64)

    def add(self, batch: np.ndarray) -> None:
        first = self.frames
        starts, bins = self._place(len(batch))
        pos = first + starts
        heads = pos % self.width == 0  # a run that starts its column
        rows, cols = starts[heads], bins[heads]
        self.key_posi[cols] = batch["joint_posi"][rows]
        self.key_lost[cols] = batch["lost"][rows]
        self.key_frame[cols] = batch["frame"][rows]
        for t in self.targets:
            if first <= t < self.frames:
                r = t - first
                self.poses[t] = Pose(t, int(batch["frame"][r]), batch["joint_posi"][r].copy(),
                                     batch["lost"][r].copy())

    def _halve(self) -> None:
        _pairs(self.key_posi, "first", np.nan)
        _pairs(self.key_lost, "first", LOST_UNKNOWN)
        _pairs(self.key_frame, "first")

    def middle(self) -> Pose | None:
        """The first frame of the column holding the middle frame (within one column's width of
        the middle); None for an empty capture."""
        if not self.frames:
            return None
        col = ((self.frames - 1) // 2) // self.width
        return Pose(col * self.width, int(self.key_frame[col]), self.key_posi[col].copy(),
                    self.key_lost[col].copy())


@dataclass
class Timing:
    """Frames received and frames missing (gaps, by the frame numbers) per bin of receive time
    (``recv_mono_ns``, else ``recv_wall_ns``), from the first frame's receive time. Bins are
    ``width_ns`` wide (at least ``min_width_ns``, doubling as ``PositionBins`` do); frames
    without a receive time are counted in ``untimed`` only."""

    max_bins: int = TIMING_BINS
    min_width_ns: int = TIMING_MIN_WIDTH_NS
    clock: str | None = None
    start_ns: int = 0
    last_ns: int = 0
    width_ns: int = 0
    timed: int = 0
    untimed: int = 0
    counts: np.ndarray = field(init=False, repr=False)
    missing: np.ndarray = field(init=False, repr=False)
    numbers: FrameNumbers = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.max_bins = _check_bins(self.max_bins)
        self.width_ns = int(self.min_width_ns)
        self.counts = np.zeros(self.max_bins, np.int64)
        self.missing = np.zeros(self.max_bins, np.int64)
        self.numbers = FrameNumbers()

    def add(self, batch: np.ndarray) -> None:
        if self.clock is None:
            for name in ("recv_mono_ns", "recv_wall_ns"):
                t = batch[name]
                if (t != 0).any():
                    self.clock = name
                    self.start_ns = int(t[np.flatnonzero(t != 0)[0]])
                    break
            else:
                self.untimed += len(batch)
                return
        t = batch[self.clock]
        ok = t != 0
        self.untimed += int(len(t) - ok.sum())
        if not ok.any():
            return
        t, numbers = t[ok], batch["frame"][ok]
        rel = np.maximum(t - self.start_ns, 0)
        while int(rel.max()) >= self.max_bins * self.width_ns:
            _pairs(self.counts, "sum")
            _pairs(self.missing, "sum")
            self.width_ns *= 2
        self.timed += len(t)
        self.last_ns = max(self.last_ns, int(t.max()))
        idx = rel // self.width_ns
        starts, bins = _runs(idx)
        ends = np.append(starts[1:], len(idx))
        for a, b, col in zip(starts.tolist(), ends.tolist(), bins.tolist(), strict=True):
            self.counts[col] += b - a
            before = self.numbers.gaps
            self.numbers.note_many(numbers[a:b].tolist())
            self.missing[col] += self.numbers.gaps - before  # a late frame takes one back

    @property
    def columns(self) -> int:
        if not self.timed:
            return 0
        return int((self.last_ns - self.start_ns) // self.width_ns) + 1

    def seconds(self) -> np.ndarray:
        """Start of each bin, seconds from the first receive time."""
        return np.arange(self.columns, dtype=np.float64) * self.width_ns / 1e9

    def rate(self) -> np.ndarray:
        """Frames per second received in each bin. The last bin is cut short by the end of the
        capture: it is counted over the time from its start to the last receive time plus one
        mean frame interval."""
        n = self.columns
        width = np.full(n, self.width_ns / 1e9)
        if n:
            step = (self.last_ns - self.start_ns) / max(self.timed - 1, 1) / 1e9
            width[-1] = min(width[-1], (self.last_ns - self.start_ns) / 1e9
                            - (n - 1) * self.width_ns / 1e9 + step)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(width > 0, self.counts[:n] / width, np.nan)


@dataclass
class Reductions:
    """Every panel's reduction of one pass over a capture."""

    lost: LostMap
    trajectories: Trajectories
    snapshot: Snapshot
    timing: Timing

    @property
    def frames(self) -> int:
        return self.lost.frames

    def add(self, batch: np.ndarray) -> None:
        batch = as_frames(batch)
        if not len(batch):
            return
        self.lost.add(batch)
        self.trajectories.add(batch)
        self.snapshot.add(batch)
        self.timing.add(batch)

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array the reductions hold, by name: their size does not depend on the
        capture's length."""
        out = {}
        for name in ("lost", "trajectories", "snapshot", "timing"):
            part = getattr(self, name)
            for key, value in vars(part).items():
                if isinstance(value, np.ndarray):
                    out[f"{name}.{key}"] = value
        return out


def reduce_frames(batches: Iterable[np.ndarray], *, joints: Sequence[int] = (0,),
                  targets: Sequence[int] = (), max_bins: int = MAX_BINS,
                  timing_bins: int = TIMING_BINS,
                  segments: int = N_SEGMENTS) -> Reductions:
    """One pass over ``batches`` (FRAME_DTYPE arrays of one avatar) into every reduction."""
    red = Reductions(
        LostMap(max_bins=max_bins, segments=segments),
        Trajectories(max_bins=max_bins, joints=joints),
        Snapshot(max_bins=max_bins, targets=targets, segments=segments),
        Timing(max_bins=timing_bins),
    )
    for batch in batches:
        red.add(batch)
    return red


__all__ = ["MAX_BINS", "TIMING_BINS", "TIMING_MIN_WIDTH_NS", "LostMap",
           "Pose", "PositionBins", "Reductions", "Snapshot", "Timing", "Trajectories",
           "reduce_frames"]

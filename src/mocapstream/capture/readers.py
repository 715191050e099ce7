"""Readers of every kind of capture behind one interface (what ``open_capture`` returns).

A reader is opened from a path and checks what it can at once (a CSV's header, a BVH file's
hierarchy and settings); it then reads its frames as often as asked, each ``frames()`` call a
new pass from the start, in batches so that memory stays bounded whatever the file's size:

- ``frames(batch_size)``: FRAME_DTYPE record arrays (a BVH file's by forward kinematics, the
  same as ``convert`` writes);
- ``poses(batch_size)``: POSE_DTYPE arrays, for the kinds that hold poses (BVH);
- ``rate_hz`` / ``rate_origin``: the rate the capture states or its receive times give (None when
  it says nothing), ``avatars``, ``metadata`` (``format``, ``skeleton``, and what the file
  says: an MCAP's session, a BVH file's rotation order), ``count()``;
- ``close()``, or ``with``: ends the passes in progress.

``rate_hz``, ``avatars`` and ``metadata`` of a recording read a sample of its first frames on
first use (an MCAP's session metadata and channels come with its first records).
"""

from __future__ import annotations

import os
import weakref
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..record import as_frames
from .kinds import CaptureError
from .rate import RATE_SAMPLE, infer_rate

#: Rows of a CSV whose receive times give its rate: text is slow to parse, and a few dozen
#: frames' windows already give a stable median.
CSV_RATE_SAMPLE = 32


class CaptureReader:
    """The interface every kind's reader has (see the module's docstring)."""

    #: ``"csv"``, ``"mcap"`` or ``"bvh"``: the row of the kinds table that opened it.
    kind: str = ""
    #: What ``frames()`` makes natively: ``"records"``, or ``"poses"`` (turned into records).
    holds: str = "records"

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        # passes in progress; weakly, so that a replay looping for hours keeps no finished ones
        self._passes: weakref.WeakSet[Any] = weakref.WeakSet()
        self._probed = False
        self._rate: float | None = None
        self._rate_origin: str | None = None
        self._avatars: list[int] = []
        self._metadata: dict[str, Any] = {"format": self.kind}

    # -- what the capture says --------------------------------------------------------------
    def _probe(self) -> None:
        """Fill rate, avatars and metadata (once)."""

    def _probed_once(self) -> None:
        if not self._probed:
            self._probed = True
            self._probe()

    @property
    def rate_hz(self) -> float | None:
        """Frames per second the capture states or its receive times give; None: unknown."""
        self._probed_once()
        return self._rate

    @property
    def rate_origin(self) -> str | None:
        """Where ``rate_hz`` comes from: ``"recv times"``, ``"file name"``, ``"recorded rate"``,
        ``"BVH Frame Time"``; None without a rate."""
        self._probed_once()
        return self._rate_origin if self._rate is not None else None

    @property
    def avatars(self) -> list[int]:
        """The avatar indices of the frames (ascending)."""
        self._probed_once()
        return list(self._avatars)

    @property
    def metadata(self) -> dict[str, Any]:
        """``format`` and ``skeleton`` (None where the file does not say), and whatever else the
        file states."""
        self._probed_once()
        return dict(self._metadata)

    def count(self) -> int | None:
        """How many frames the capture holds, where that can be told without parsing them; None
        when it cannot."""
        return None

    # -- reading ------------------------------------------------------------------------------
    def frames(self, batch_size: int = 1024) -> Iterator[np.ndarray]:
        """A pass over the capture from its start: FRAME_DTYPE arrays of at most
        ``batch_size`` records."""
        raise NotImplementedError

    def poses(self, batch_size: int = 1024) -> Iterator[np.ndarray]:
        """A pass over a capture of poses (BVH): POSE_DTYPE arrays of at most ``batch_size``
        poses (``codecs.pose.Pose.from_row`` gives one as an object)."""
        raise CaptureError(f"{self.path}: a {self.kind.upper()} capture holds records, not "
                           "poses: read it with frames()")

    def _track(self, it: Any) -> Any:
        self._passes.add(it)
        return it

    def close(self) -> None:
        """End every pass in progress (their files close)."""
        passes = list(self._passes)
        self._passes.clear()
        for it in passes:
            close = getattr(it, "close", None)
            if close is not None:
                close()

    def __enter__(self) -> CaptureReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {str(self.path)!r}>"


def _check_file(path: Path) -> None:
    if not path.is_file():
        raise CaptureError(f"{path}: no such file")


class CsvCaptureReader(CaptureReader):
    """A dataset CSV (``.csv`` or gzip). ``avatar``: the avatar index its records get (the
    layout has none; default 0). ``skeleton``: the segment names to expect (default: the
    header's). ``strict``: a last row cut short (a killed writer) is an error rather than
    dropped with a ``TornRowWarning``. ``check_count``: compare Axis Studio's frame-count line
    with the rows read."""

    kind = "csv"

    def __init__(self, path: str | os.PathLike[str], *, avatar: int = 0,
                 skeleton: Any = None, strict: bool = False, check_count: bool = True) -> None:
        super().__init__(path)
        _check_file(self.path)
        from .csv import CsvReader

        self.avatar = int(avatar)
        self._options = {"skeleton": skeleton, "avatar": self.avatar, "check_count": check_count,
                         "allow_torn_tail": not strict}
        head = CsvReader(self.path, batch_size=1, **self._options)  # the header, checked now
        head.close()
        self.skeleton = head.skeleton
        self._options["skeleton"] = head.skeleton
        self._avatars = [self.avatar]
        self._metadata.update(skeleton=head.skeleton.name, declared_frames=head.declared_frames)

    def _probe(self) -> None:
        from .csv import CsvReader
        from .csv_info import rate_from_name

        sample = CsvReader(self.path, batch_size=CSV_RATE_SAMPLE, **self._options)
        try:
            first = next(sample, None)
        finally:
            sample.close()
        self._rate, self._rate_origin = (infer_rate(first) if first is not None else None,
                                         "recv times")
        if self._rate is None:
            self._rate, self._rate_origin = rate_from_name(self.path), "file name"

    def frames(self, batch_size: int = 1024) -> Iterator[np.ndarray]:
        """A ``CsvReader``: it also says ``rows_read``, ``torn_tail`` and ``stream_cut``."""
        from .csv import CsvReader

        return self._track(CsvReader(self.path, batch_size=batch_size, **self._options))

    def count(self) -> int | None:
        """The file's lines (read, not parsed; small reads, so the GIL is held briefly)."""
        import gzip

        try:
            with open(self.path, "rb") as raw:
                gz = raw.read(2) == b"\x1f\x8b"
                raw.seek(0)
                f = gzip.open(raw) if gz else raw
                lines, last = 0, b"\n"
                while block := f.read(1 << 18):
                    lines += block.count(b"\n")
                    last = block[-1:]
        except (OSError, EOFError):
            return None
        return max(0, lines - 1 + (last != b"\n"))  # the header line; a last line unended


class McapCaptureReader(CaptureReader):
    """An MCAP recording (``capture.mcap``): any number of avatars, a channel each.

    ``avatar``: read that avatar's frames only (default: every avatar, in file order).
    ``skip_damaged``: a damaged chunk is skipped (recorded in ``damage``) rather than raising
    ``McapFormatError``. ``strict``: a file that was not closed raises at its end rather than
    warning. The integrity of the latest pass (``closed``, ``damage``, ``damage_summary()``,
    ``damage_text()``) is that of the ``McapCapture`` in ``capture``."""

    kind = "mcap"

    def __init__(self, path: str | os.PathLike[str], *, avatar: int | None = None,
                 skip_damaged: bool = False, strict: bool = False) -> None:
        super().__init__(path)
        _check_file(self.path)
        self.avatar = None if avatar is None else int(avatar)
        self.skip_damaged = skip_damaged
        self.strict = strict
        self.capture: Any = None  # the McapCapture of the latest pass

    def _passes_of(self, batch_size: int, *, skip: bool, strict: bool,
                   avatar: int | None) -> Iterator[np.ndarray]:
        from .mcap import open_mcap

        cap = open_mcap(self.path)
        self.capture = cap
        for item in cap.batches(batch_size, strict=strict, skip_damaged=skip):
            arr = as_frames(np.asarray(item))
            if avatar is not None:
                arr = arr[arr["avatar"] == avatar]
            if len(arr):
                yield arr

    def _probe(self) -> None:
        """The first ``RATE_SAMPLE`` frames (of ``avatar``, else of the first avatar seen):
        their receive times give the rate, the channels read the avatars and their names.
        Damaged chunks are left out of the sample: a pass reports them (or skips them)."""
        from .mcap import open_mcap

        cap = open_mcap(self.path)
        got: list[np.ndarray] = []
        seen: set[int] = set()
        wanted = self.avatar
        size = 0
        it = cap.batches(4096, skip_damaged=True)
        try:
            for item in it:
                arr = as_frames(np.asarray(item))
                if not len(arr):
                    continue
                seen.update(np.unique(arr["avatar"]).tolist())
                if wanted is None:
                    wanted = int(arr["avatar"][0])
                arr = arr[arr["avatar"] == wanted]
                got.append(arr)
                size += len(arr)
                if size >= RATE_SAMPLE:
                    break
        finally:
            it.close()
        names = {ch.avatar: ch.name for ch in cap.channels.values() if ch.avatar is not None}
        seen.update(a for a in names if self.avatar is None)
        self._avatars = sorted(seen) if self.avatar is None else [self.avatar]
        session = dict(cap.session)
        sample = np.concatenate(got)[:RATE_SAMPLE] if got else None
        self._rate = infer_rate(sample) if sample is not None else None
        self._rate_origin = "recv times"
        if self._rate is None:
            try:
                rate = float(session.get("rate_hz", ""))
            except ValueError:
                rate = 0.0
            # ``convert`` writes the rate its input stated when the frames have no receive times
            self._rate, self._rate_origin = (rate if rate > 0 else None), "recorded rate"
        self._metadata.update(skeleton=session.get("skeleton") or None, session=session,
                              avatar_names={a: n for a, n in sorted(names.items()) if n},
                              compression=session.get("compression"))

    def frames(self, batch_size: int = 1024) -> Iterator[np.ndarray]:
        return self._track(self._passes_of(batch_size, skip=self.skip_damaged,
                                           strict=self.strict, avatar=self.avatar))

    @property
    def closed(self) -> bool | None:
        """Whether the file was closed by its writer (None until a pass reached its end)."""
        return None if self.capture is None else self.capture.closed

    @property
    def damage(self) -> list:
        """The damaged parts the latest pass skipped (``skip_damaged``)."""
        return [] if self.capture is None else list(self.capture.damage)

    def damage_summary(self) -> dict | None:
        """The latest pass's damage as JSON, None when there was none."""
        cap = self.capture
        if cap is None or not (cap.damage or cap.orphan_messages):
            return None
        return cap.damage_summary()

    def damage_text(self) -> str:
        """The latest pass's damage in words ("" when there was none)."""
        return "" if self.capture is None else self.capture.damage_text()

    def count(self) -> int | None:
        """From the file's summary statistics (no frame is read); None without them (a file
        its writer did not close)."""
        from .mcap import mcap_frame_counts

        try:
            counts = mcap_frame_counts(self.path)
        except (OSError, ValueError):  # unreadable or damaged: the count is unknown
            return None
        if counts is None:
            return None
        return sum(n for a, n in counts.items() if self.avatar is None or a == self.avatar)


class BvhCaptureReader(CaptureReader):
    """A BVH motion file (``.bvh``, ``.bvh.gz``): joint rotations, and translations for the root
    or every joint. ``skeleton`` / ``rotation_order``: what the file must state (None: what it
    states); a contradiction raises ``BvhSettingsError`` now. ``avatar`` / ``avatar_name``: what
    its poses and records carry. Its records are made by the forward kinematics of a live BVH
    stream (``BvhMotion.to_frames``)."""

    kind = "bvh"
    holds = "poses"

    def __init__(self, path: str | os.PathLike[str], *, skeleton: Any = None,
                 rotation_order: str | None = None, avatar: int = 0,
                 avatar_name: str = "") -> None:
        super().__init__(path)
        _check_file(self.path)
        from .bvh_file import read_bvh

        self.motion = read_bvh(self.path, load=False)  # the header now, values streamed
        self.skeleton, self.rotation_order = self.motion.settings(skeleton, rotation_order)
        self.avatar, self.avatar_name = int(avatar), avatar_name
        ft = float(self.motion.frame_time)
        self._probed = True
        self._rate, self._rate_origin = (1.0 / ft if ft > 0 else None), "BVH Frame Time"
        self._avatars = [self.avatar]
        self._metadata.update(
            skeleton=self.skeleton.name, rotation_order=self.rotation_order, frame_time_s=ft,
            frames=self.motion.n_frames,
            per_joint_translation=self.motion.per_joint_translation,
        )

    def count(self) -> int | None:
        """The file's ``Frames:`` line."""
        return int(self.motion.n_frames)

    def frames(self, batch_size: int = 1024) -> Iterator[np.ndarray]:
        return self._track(self.motion.to_frames(
            self.avatar, skeleton=self.skeleton, rotation_order=self.rotation_order,
            batch_size=batch_size))

    def poses(self, batch_size: int = 1024) -> Iterator[np.ndarray]:
        """POSE_DTYPE batches in the wire layout: the replay path (a joint without position
        channels has NaN translation, as a WithDisp 0 stream carries it)."""
        return self._track(self.motion.pose_arrays(
            self.avatar, skeleton=self.skeleton, rotation_order=self.rotation_order,
            batch_size=batch_size))


__all__ = ["CSV_RATE_SAMPLE", "BvhCaptureReader", "CaptureReader", "CsvCaptureReader",
           "McapCaptureReader"]

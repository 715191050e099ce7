"""Long recordings in several files, each complete on its own (``record --split-duration`` and
``--split-size``), and the name a recording gets without ``--out``.

``SplitSink`` sits where a recorder's sink does (in its writer thread) and hands each frame to
exactly one part: it closes the part in progress (an MCAP with its summary and footer, CSV files
flushed and closed, every avatar's file at the same frame) and opens the next between two
frames, so no frame is lost or written twice, and any part reads alone.

Names: with splitting, every part is numbered from 1, the first included, four digits before the
extension: ``take.mcap`` -> ``take_0001.mcap``, ``take_0002.mcap``...; ``take.csv.gz`` ->
``take_0001.csv.gz`` (other avatars ``take_0001.avatar1.csv.gz``, as without splitting).

When a part ends:

- ``duration_s``: by the frames' receive time (``recv_wall_ns``, the receiving machine's clock;
  a frame without one takes the recorder's clock as it is written). Parts cover consecutive
  slots of ``duration_s`` from the first frame's time: the first frame at or after a slot's end
  opens the next part (a silence longer than a slot opens no empty file).
- ``size_bytes``: once the part's files hold ``size_bytes`` (what is on disk plus what the
  writers hold, estimated: the chunk in progress uncompressed, gzip at its ratio so far).
  Batches are cut so that a part ends within a few frames of the size.
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .output_files import split_name

#: Frames written first into a new part when splitting by size: its size per frame is measured
#: from them before larger pieces go in.
_PROBE_FRAMES = 16


def part_path(out: str | os.PathLike[str], k: int) -> Path:
    """The ``k``-th part (from 1) of a split recording: ``take.mcap`` -> ``take_0001.mcap``."""
    out = Path(out)
    stem, ext = split_name(out)
    return out.with_name(f"{stem}_{int(k):04d}{ext}")


def existing_parts(out: str | os.PathLike[str]) -> list[Path]:
    """Files already in ``out``'s directory that a split recording to ``out`` would write (any
    part number, any avatar's file)."""
    out = Path(out)
    stem, ext = split_name(out)
    pattern = re.compile(re.escape(stem) + r"_\d{4,}(\.avatar\d+)?" + re.escape(ext) + "$")
    try:
        names = os.listdir(out.parent)
    except OSError:
        return []
    return sorted(out.parent / n for n in names if pattern.match(n))


def default_name(directory: str | os.PathLike[str] = ".", ext: str = ".mcap",
                 now: float | None = None, *, split: bool = False) -> Path:
    """``mocapstream-YYYYMMDD-HHMMSS<ext>`` (local time) in ``directory``; ``-2``, ``-3``... is
    appended when a recording of the same second is there already."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now))
    base = Path(directory) / f"mocapstream-{stamp}{ext}"
    n = 1
    while True:
        path = base if n == 1 else base.with_name(f"mocapstream-{stamp}-{n}{ext}")
        taken = existing_parts(path) if split else []
        if not path.exists() and not taken:
            return path
        n += 1


class SplitSink:
    """A sink that writes consecutive parts through ``open_part(path, main_avatar, k)`` sinks
    (``k`` from 1).

    ``main_avatar`` is the avatar that wrote the first part's base name (CSV: the first avatar
    seen), so that each avatar keeps its file name from part to part.
    """

    def __init__(
        self,
        out: str | os.PathLike[str],
        open_part: Callable[[Path, int | None, int], Any],
        *,
        duration_s: float | None = None,
        size_bytes: int | None = None,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        if duration_s is not None and not duration_s > 0:
            raise ValueError(f"split duration must be positive, got {duration_s!r}")
        if size_bytes is not None and not size_bytes > 0:
            raise ValueError(f"split size must be positive, got {size_bytes!r}")
        self.out = Path(out)
        self.duration_ns = None if duration_s is None else round(duration_s * 1e9)
        self.size_bytes = size_bytes
        self._open_part = open_part
        self._clock_ns = clock_ns
        self._parts: list[Any] = []
        self._part_frames = 0
        self._t0: int | None = None
        self._slot_end: int | None = None
        self._main: int | None = None
        self._closed = False
        self.current: Path | None = None

    @property
    def parts(self) -> int:
        return len(self._parts)

    def _sink(self) -> Any:
        if not self._parts:
            self._next()
        return self._parts[-1]

    def _next(self) -> None:
        path = part_path(self.out, len(self._parts) + 1)
        sink = self._open_part(path, self._main, len(self._parts) + 1)
        self._parts.append(sink)
        self._part_frames = 0
        self.current = path

    def _roll(self, why: str) -> None:
        sink = self._parts[-1]
        if self._main is None:
            files = sink.files()
            self._main = next(iter(files), None)
        sink.close({"part": len(self._parts), "stop_reason": f"split ({why})",
                    "next_file": str(part_path(self.out, len(self._parts) + 1))})
        self._next()

    def _times(self, frames: np.ndarray) -> np.ndarray:
        t = frames["recv_wall_ns"].astype(np.int64)
        if len(t) and t.min() <= 0:
            t = np.where(t > 0, t, self._clock_ns())
        return t

    def write(self, frames: np.ndarray) -> None:
        i, n = 0, len(frames)
        times = self._times(frames) if self.duration_ns is not None and n else None
        while i < n:
            sink = self._sink()
            j = n
            if times is not None:
                if self._t0 is None:
                    self._t0 = int(times[0])
                    self._slot_end = self._t0 + self.duration_ns
                t = int(times[i])
                if t >= self._slot_end:  # the first frame of a later slot: it opens a part
                    self._slot_end = self._t0 + ((t - self._t0) // self.duration_ns + 1) * (
                        self.duration_ns
                    )
                    if self._part_frames:
                        self._roll("duration")
                        continue
                over = np.flatnonzero(times[i:] >= self._slot_end)
                if over.size:
                    j = i + int(over[0])
            if self.size_bytes is not None:
                size = sink.size()
                if self._part_frames and size >= self.size_bytes:
                    self._roll("size")
                    continue
                if self._part_frames == 0:
                    j = min(j, i + _PROBE_FRAMES)
                else:
                    per_frame = max(1.0, size / self._part_frames)
                    fit = int(np.ceil((self.size_bytes - size) / per_frame))
                    j = min(j, i + max(1, fit))
            sink.write(frames[i:j])
            self._part_frames += j - i
            i = j

    def flush(self) -> None:
        if self._parts:
            self._parts[-1].flush()

    def close(self, summary: Mapping[str, Any]) -> None:
        if self._closed:
            return
        self._closed = True
        if self._parts:
            self._parts[-1].close({**summary, "part": len(self._parts)})

    def files(self) -> dict[int, str]:
        """Each avatar's first file."""
        out: dict[int, str] = {}
        for sink in self._parts:
            for a, p in sink.files().items():
                out.setdefault(a, p)
        return out

    def outputs(self) -> list[dict]:
        """Every file written, in order, with its frame count."""
        return [o for sink in self._parts for o in sink.outputs()]

    def size(self) -> int:
        return sum(s.size() for s in self._parts)


__all__ = ["SplitSink", "default_name", "existing_parts", "part_path"]

"""Record a live stream to disk without losing frames and without blocking the event loop.

The event loop only moves batches from a subscription (the receiver's ``block`` policy, or a
ZeroMQ subscription) into a bounded queue; a writer thread formats and writes them (a 240-row
CSV chunk takes 70-185 ms: far longer than a socket buffer lasts). Nothing the recorder was given
is dropped: when the queue is full the loop stops reading, the receiver's block policy keeps the
frames in its spill, and only if that overflows too does the receiver skip frames; the recorder
then says so loudly (log error) and counts them in ``skipped_by_receiver``.

The writer flushes whole rows / whole MCAP chunks (each flush closes the chunk in progress, with
its CRC) at least every ``flush_interval`` s (0.5 s by default), so a SIGKILL loses at most that
much, and never leaves a torn row or record.

Sinks are what ``create_capture`` makes for the output's kind (``capture.sinks``): one ``.mcap``
file with a channel per avatar, or a dataset CSV per avatar (the first avatar seen writes
``--out`` exactly, any other ``k`` writes ``<stem>.avatar<k><ext>`` next to it). The summary
lists the file of each avatar.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import numbers
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import numpy as np

from ..errors import MocapstreamError
from .kinds import CaptureError, capture_kind
from .sinks import CsvSink, McapSink, avatar_path

log = logging.getLogger("mocapstream.record")

#: Frames the writer queue holds before the loop stops reading (about 4 s of 10 performers at
#: 240 Hz, 48 MB); beyond it the receiver's own block spill takes over.
DEFAULT_QUEUE_FRAMES = 10_000
DEFAULT_FLUSH_INTERVAL = 0.5


class RecorderError(MocapstreamError):
    """The recording could not go on (the writer failed: disk full, permissions...)."""


class Sink(Protocol):
    def write(self, frames: np.ndarray) -> None: ...
    def flush(self) -> None: ...
    def close(self, summary: Mapping[str, Any] | None = None) -> None: ...
    def files(self) -> dict[int, str]: ...


def output_format(path: str | os.PathLike[str]) -> str:
    """``"csv"`` (``.csv``, ``.csv.gz``) or ``"mcap"`` from the file name (the kinds table's
    word); ``ValueError`` (``CaptureError``) for a name of no writable kind."""
    return capture_kind(path, writable=True, what="output format").name


def open_sink(
    out: str | os.PathLike[str],
    *,
    overwrite: bool = False,
    metadata: Mapping[str, str] | None = None,
    names: Callable[[], Mapping[int, str]] | None = None,
    skeleton: Any = None,
    compression: str = "none",
    split_duration: float | None = None,
    split_size: int | None = None,
    foxglove: bool = False,
) -> Sink:
    """The sink ``create_capture`` makes for ``out``; refuses an existing file unless
    ``overwrite``. ``metadata``, ``names`` and ``compression`` (``none``, ``zstd``, ``lz4``)
    are for MCAP output (``compression`` other than ``none`` for a CSV raises
    ``CaptureError``). ``split_duration`` (s) / ``split_size`` (bytes): numbered parts, each
    complete on its own (``capture.split``). ``foxglove``: MCAP output also carries each
    avatar's Foxglove channels (``capture.mcap_scene``), in every part."""
    from .open import create_capture

    kind = capture_kind(out, writable=True, what="output format")
    if not kind.live:  # a recording must be readable while it runs and after a kill
        raise CaptureError(f"{out}: a recording is .mcap, .csv or .csv.gz, not "
                           f"{kind.title} (a {kind.title} file is readable only "
                           "once complete): record to .mcap and convert it")
    mcap = "metadata" in kind.write_options  # a kind that keeps the session in the file

    def one(path: str | os.PathLike[str], main: int | None = None, part: int = 0) -> Sink:
        if mcap:
            meta = dict(metadata or {})
            if part:
                meta["split_part"] = str(part)
            return create_capture(path, overwrite=overwrite, metadata=meta, names=names,
                                  compression=compression, foxglove=foxglove or None)
        return create_capture(path, overwrite=overwrite, skeleton=skeleton, main_avatar=main,
                              compression=None if compression == "none" else compression)

    if split_duration is None and split_size is None:
        return one(out)
    from .split import SplitSink, part_path

    first = part_path(out, 1)
    if first.exists() and not overwrite:
        raise FileExistsError(f"{first} exists (pass --overwrite to replace it)")
    return SplitSink(
        out,
        one,
        duration_s=split_duration,
        size_bytes=split_size,
    )


_STOP = object()


class _WriterThread(threading.Thread):
    """Takes batches off a bounded queue (bounded in frames) and writes them to the sink."""

    def __init__(self, sink: Sink, max_frames: int, flush_interval: float) -> None:
        super().__init__(name="mocapstream-recorder", daemon=True)
        self.sink = sink
        self.max_frames = max_frames
        self.flush_interval = flush_interval
        self._q: deque[Any] = deque()
        self._queued = 0
        self._cv = threading.Condition()
        self._space_cb: Callable[[], None] | None = None
        self.written = 0
        self.flushed = 0  # frames handed to the OS by the last flush
        self.flushes = 0
        self.error: BaseException | None = None
        self.max_queued = 0

    def try_put(self, batch: np.ndarray) -> bool:
        with self._cv:
            if self._queued and self._queued + len(batch) > self.max_frames:
                return False
            self._q.append(batch)
            self._queued += len(batch)
            self.max_queued = max(self.max_queued, self._queued)
            self._cv.notify()
            return True

    def on_space(self, callback: Callable[[], None] | None) -> None:
        with self._cv:
            self._space_cb = callback

    def stop(self) -> None:
        with self._cv:
            self._q.append(_STOP)
            self._cv.notify()

    @property
    def queued(self) -> int:
        return self._queued

    def run(self) -> None:
        sink = self.sink
        last_flush = time.monotonic()
        try:
            while True:
                with self._cv:
                    if not self._q:
                        left = self.flush_interval - (time.monotonic() - last_flush)
                        self._cv.wait(max(left, 0.001))
                    item = self._q.popleft() if self._q else None
                    if item is not None and item is not _STOP:
                        self._queued -= len(item)
                    cb, self._space_cb = self._space_cb, None
                if cb is not None:
                    cb()
                if item is _STOP:
                    break
                if item is not None:
                    sink.write(item)
                    self.written += len(item)
                now = time.monotonic()
                if now - last_flush >= self.flush_interval:
                    if self.written != self.flushed:
                        sink.flush()
                        self.flushes += 1
                        self.flushed = self.written
                    last_flush = now
            sink.flush()
            self.flushed = self.written
        except BaseException as exc:  # reported to the loop side, which stops the recording
            self.error = exc
            cb = self._space_cb
            if cb is not None:
                cb()


async def record(
    source: Any,
    sink: Sink,
    *,
    frames: int | None = None,
    duration: float | None = None,
    stop: asyncio.Event | None = None,
    flush_interval: float = DEFAULT_FLUSH_INTERVAL,
    max_queue_frames: int = DEFAULT_QUEUE_FRAMES,
    batch: int = 4096,
    summary_extra: Callable[[], Mapping[str, Any]] | None = None,
    on_progress: Callable[[dict], None] | None = None,
) -> dict:
    """Move frames from ``source`` (``await source.read(n, timeout)``) into ``sink`` until
    ``frames`` are written, ``duration`` s pass, ``stop`` is set or the source closes.

    ``on_progress`` is called on the event loop after each batch and each idle read (at least
    every 0.25 s) with ``{"frames": handed to the writer, "queued": not yet written}``.

    Returns the summary (also stored in the sink on close, for MCAP).
    """
    loop = asyncio.get_running_loop()
    writer = _WriterThread(sink, max_queue_frames, flush_interval)
    writer.start()
    started = time.monotonic()
    deadline = None if duration is None else started + duration
    stop = stop or asyncio.Event()
    taken = 0
    skipped = 0
    backpressure = 0
    last_warn = 0.0
    per_avatar: dict[int, int] = {}
    reason = "source closed"
    space = asyncio.Event()
    try:
        while True:
            if stop.is_set():
                reason = "stopped"
                break
            if frames is not None and taken >= frames:
                reason = "frame count reached"
                break
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                reason = "duration reached"
                break
            if writer.error is not None:
                raise RecorderError(f"writing failed: {writer.error}") from writer.error
            timeout = 0.25 if deadline is None else max(0.001, min(0.25, deadline - now))
            want = batch if frames is None else min(batch, frames - taken)
            try:
                got = await source.read(want, timeout=timeout)
            except TimeoutError:
                if on_progress is not None:  # a stream that stalls shows it: the rate falls
                    on_progress({"frames": taken, "queued": writer.queued})
                continue
            except MocapstreamError as exc:
                # a source that had to skip frames says how many (``lost``: a ``block``
                # subscription that fell behind its ring and spill); anything else is an error
                if not isinstance(getattr(exc, "lost", None), numbers.Integral):
                    raise
                lost = int(exc.lost)
                skipped += lost
                log.error(
                    "RECORDING LOST %d FRAMES: the disk did not keep up and the receiver had to "
                    "skip them (%s)",
                    lost,
                    exc,
                )
                continue
            if len(got) == 0:
                break
            if frames is not None and len(got) > frames - taken:
                got = got[: frames - taken]
            if not got.flags.writeable or got.base is not None:
                got = got.copy()  # the writer thread must own it
            while not writer.try_put(got):
                if writer.error is not None:
                    raise RecorderError(f"writing failed: {writer.error}") from writer.error
                backpressure += 1
                if time.monotonic() - last_warn > 2.0:
                    last_warn = time.monotonic()
                    log.warning(
                        "recorder: the disk is not keeping up (%d frames queued for writing); "
                        "frames now wait in the receiver's spill",
                        writer.queued,
                    )
                space.clear()
                writer.on_space(lambda: loop.call_soon_threadsafe(space.set))
                try:
                    await asyncio.wait_for(space.wait(), 0.5)
                except asyncio.TimeoutError:
                    pass
            taken += len(got)
            avatars = got["avatar"]
            a0 = int(avatars[0])
            if not np.any(avatars != a0):
                per_avatar[a0] = per_avatar.get(a0, 0) + len(got)
            else:
                for a, c in zip(*np.unique(avatars, return_counts=True), strict=True):
                    per_avatar[int(a)] = per_avatar.get(int(a), 0) + int(c)
            if on_progress is not None:
                on_progress({"frames": taken, "queued": writer.queued})
    except BaseException as exc:
        # the source failed (e.g. a newer envelope version) or we were cancelled: keep what was
        # written, and close the file properly so that it reads back as closed
        writer.stop()
        await asyncio.to_thread(writer.join)
        with contextlib.suppress(Exception):
            sink.close({"frames_written": writer.written, "stop_reason": f"error: {exc!r}"[:500]})
        raise
    writer.stop()
    await asyncio.to_thread(writer.join)
    if writer.error is not None:
        raise RecorderError(f"writing failed: {writer.error}") from writer.error
    summary = {
        "frames_written": writer.written,
        "stop_reason": reason,
        "duration_s": round(time.monotonic() - started, 3),
        "skipped_by_receiver": skipped,
        "disk_backpressure_waits": backpressure,
        "max_queued_frames": writer.max_queued,
        "flushes": writer.flushes,
        "per_avatar": {str(a): {"frames": n} for a, n in sorted(per_avatar.items())},
    }
    if summary_extra is not None:
        extra = dict(summary_extra())
        for a, info in (extra.pop("per_avatar", None) or {}).items():
            summary["per_avatar"].setdefault(str(a), {"frames": 0}).update(info)
        summary.update(extra)
    for a, path in sink.files().items():
        summary["per_avatar"].setdefault(str(a), {"frames": 0})["file"] = path
    outputs = getattr(sink, "outputs", None)
    if outputs is not None:
        summary["files"] = outputs()  # every file, in order (several with splitting)
    await asyncio.to_thread(sink.close, summary)
    if skipped:
        log.error("recording is missing %d frames the receiver had to skip", skipped)
    return summary


def source_summary(stats: Mapping[str, Any]) -> dict:
    """Loss counters of a source's ``stats()`` (a ``Receiver`` or a ZeroMQ subscription), in
    the recorder summary's shape: totals plus ``per_avatar``."""
    per: dict[str, dict] = {}
    if "streams" in stats:  # mocapstream.Receiver
        for a, s in stats["streams"].items():
            per[str(a)] = {
                "name": s.get("name", ""),
                "received": s.get("frames", 0),
                "gaps": s.get("gaps", 0),
                "duplicates": s.get("duplicates", 0),
                "restarts": s.get("restarts", 0),
                "lost_pct": s.get("lost_pct"),
            }
        rx = stats.get("receiver", {})
        return {
            "gaps": sum(p["gaps"] for p in per.values()),
            "kernel_drops": (rx.get("udp") or {}).get("kernel_drops"),
            "malformed": rx.get("malformed_total", 0),
            "malformed_by_kind": rx.get("malformed", {}),
            "per_avatar": per,
        }
    if "avatars" in stats:  # mocapstream.zmq subscription
        for a, s in stats["avatars"].items():
            per[str(a)] = {
                "name": s.get("name", ""),
                "received": s.get("received", 0),
                "gaps": s.get("gaps", 0),
                "dropped_by_zeromq": s.get("dropped", 0),
                "duplicates": s.get("duplicates", 0),
                "restarts": s.get("restarts", 0),
            }
        return {
            "gaps": stats.get("gaps", 0),
            "dropped_by_zeromq": stats.get("dropped", 0),
            "malformed": stats.get("malformed", 0),
            "malformed_by_kind": stats.get("malformed_by_kind", {}),
            "per_avatar": per,
        }
    return {}


def source_names(stats: Mapping[str, Any]) -> dict[int, str]:
    """Avatar index -> name from a source's ``stats()``."""
    table = stats.get("streams") or stats.get("avatars") or {}
    return {int(a): s.get("name", "") or "" for a, s in table.items()}


__all__ = [
    "DEFAULT_FLUSH_INTERVAL",
    "DEFAULT_QUEUE_FRAMES",
    "CsvSink",
    "McapSink",
    "RecorderError",
    "Sink",
    "avatar_path",
    "open_sink",
    "output_format",
    "record",
    "source_names",
    "source_summary",
]

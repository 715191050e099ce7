"""Text output that never makes the caller wait: a bounded queue drained by a writer thread.

A receiver runs on its event loop; one blocking ``write`` to a pipe nobody reads (or a terminal
paused with Ctrl-S) would stop it reading its socket, and the kernel drops the datagrams. So the
live views and stats lines go through a ``LineWriter``: ``write`` queues the text and returns at
once; a daemon thread does the blocking writes. When the queue is full (the consumer is not
keeping up) the text is dropped and counted, never the frames. ``close`` waits, for a bounded
time, until the last text (the final summary) is written.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from typing import Any, TextIO

FINAL_TIMEOUT_S = 10.0
"""How long ``close`` waits for the consumer to take the final text before giving up."""

MAX_PENDING = 4
"""Texts queued behind the one being written; one more is dropped (the pipe's own buffer, 64 KiB
on Linux, absorbs the usual bursts before this queue fills)."""


def _fileno(out: Any) -> int | None:
    try:
        return int(out.fileno())
    except (AttributeError, OSError, ValueError):  # StringIO (UnsupportedOperation), fakes
        return None


class LineWriter:
    """Writes texts to ``out`` from a daemon thread; ``write`` never blocks.

    On a real file (one with a ``fileno``) the thread writes the encoded bytes with ``os.write``,
    past ``out``'s own buffer: a thread blocked inside a buffered stream's lock would make the
    interpreter's exit-time flush of ``sys.stdout`` wait (or abort). ``out`` is flushed once,
    here, so what was printed before comes first. A reader that went away (``BrokenPipeError``)
    or any other write error ends the writing quietly: ``broken`` is set, ``on_broken`` is called
    (from the writer thread) and later texts are counted as dropped.
    """

    def __init__(
        self,
        out: TextIO,
        *,
        max_pending: int = MAX_PENDING,
        on_broken: Callable[[], Any] | None = None,
    ) -> None:
        self.out = out
        self.on_broken = on_broken
        self.broken = False
        self.error: BaseException | None = None
        self._fd = _fileno(out)
        self._encoding = getattr(out, "encoding", None) or "utf-8"
        self._queue: queue.Queue[str | None] = queue.Queue(max(1, max_pending))
        self._done = threading.Condition()
        self._queued = 0  # texts accepted (under _done)
        self._finished = 0  # texts the thread is through with, written or not (under _done)
        self._written = 0
        self._dropped = 0
        self._thread: threading.Thread | None = None
        self._closed = False
        with contextlib.suppress(OSError, ValueError):
            out.flush()

    @property
    def dropped(self) -> int:
        """Texts not written: the queue was full, or the output broke before they were."""
        with self._done:
            return self._dropped

    @property
    def written(self) -> int:
        with self._done:
            return self._written

    def write(self, text: str) -> bool:
        """Queue ``text``; False (and counted in ``dropped``) when it cannot be queued now."""
        return self._put(text, None)

    def close(self, text: str | None = None, *, timeout: float = FINAL_TIMEOUT_S) -> bool:
        """Queue ``text`` (waiting for room) and wait until everything queued is written, at
        most ``timeout`` seconds in all. True when all of it was written; False when the output
        broke or did not drain in time (the thread is then left blocked; it is a daemon, so the
        process can still exit)."""
        deadline = time.monotonic() + timeout
        if text is not None and not self._put(text, deadline):
            self._closed = True
            return False
        self._closed = True
        with self._done:
            while self._finished < self._queued:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._done.wait(left)
            ok = not self.broken
        if self._thread is not None:
            with contextlib.suppress(queue.Full):
                self._queue.put_nowait(None)  # empty by now: the thread ends
        return ok

    def _put(self, text: str, deadline: float | None) -> bool:
        if self._closed or self.broken:
            self._count_drop()
            return False
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="mocapstream-output",
                                            daemon=True)
            self._thread.start()
        with self._done:
            self._queued += 1
        try:
            if deadline is None:
                self._queue.put_nowait(text)
            else:
                self._queue.put(text, timeout=max(0.0, deadline - time.monotonic()))
        except queue.Full:
            with self._done:
                self._queued -= 1
            self._count_drop()
            return False
        return True

    def _count_drop(self, n: int = 1) -> None:
        with self._done:
            self._dropped += n

    def _run(self) -> None:
        while True:
            text = self._queue.get()
            if text is None:
                return
            ok = False
            if not self.broken:
                try:
                    self._write(text)
                    ok = True
                except (OSError, ValueError) as exc:  # EPIPE, EIO, a closed file
                    self._break(exc)
            with self._done:
                if ok:
                    self._written += 1
                else:
                    self._dropped += 1
                self._finished += 1
                self._done.notify_all()

    def _write(self, text: str) -> None:
        if self._fd is None:
            self.out.write(text)
            self.out.flush()
            return
        data = memoryview(text.encode(self._encoding, errors="replace"))
        while data:
            data = data[os.write(self._fd, data):]

    def _break(self, exc: BaseException) -> None:
        self.broken = True
        self.error = exc
        if self.on_broken is not None:
            with contextlib.suppress(Exception):
                self.on_broken()


class LineLogHandler(logging.Handler):
    """A logging handler that writes through a ``LineWriter``: a warning logged on the receiving
    loop (a new kind of bad packet, say) never waits for a stderr nobody reads. Records that
    cannot be queued are counted in ``writer.dropped``."""

    def __init__(self, writer: LineWriter, level: int = logging.NOTSET) -> None:
        super().__init__(level)
        self.writer = writer

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = self.format(record)
        except Exception:
            self.handleError(record)
            return
        self.writer.write(text + "\n")


def write_bounded(out: TextIO, text: str, *, timeout: float = FINAL_TIMEOUT_S) -> bool:
    """Write ``text`` to ``out``, waiting at most ``timeout`` seconds; True when written."""
    return LineWriter(out).close(text, timeout=timeout)


__all__ = ["FINAL_TIMEOUT_S", "MAX_PENDING", "LineLogHandler", "LineWriter", "write_bounded"]

"""A capture read by its own thread, a bounded number of batches ahead of the sender.

A file's next batch can take milliseconds: the CSV child process parses while the sender waits
on its pipe, and a loaded machine deschedules it. The sender must never wait on a read at a
deadline, so each file source gets a reader thread that keeps up to ``depth`` batches ready
(bounded memory, whatever the file size). A read in this process (MCAP, a CSV parsed in a
thread) holds the GIL, which the sender needs at its deadlines: unless the queue runs low, each
read starts just after a send (``gate``), when it has a whole frame period to itself.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

from .pacing import wait_until
from .sources import Source

#: Batches each reader keeps ready (at ``BATCH_FRAMES`` per batch: about 2 s at 240 Hz).
READ_AHEAD_BATCHES = 16
#: A gated read starts this long after the send it waits for (the send is done by then).
GATE_AFTER_NS = 150_000


class _PassEnd:
    pass


class _Failed:
    def __init__(self, error: BaseException) -> None:
        self.error = error


_PASS_END = _PassEnd()


class ReadAhead:
    """Looks like the ``Source`` it wraps to ``ticks.ReplayTicks`` (``kind``, ``batches()``,
    ``take_skipped()``), but its batches come from a thread that reads ahead. ``passes``:
    read the capture again after its end (a looping replay); ``next_due_ns`` returns the next
    send's deadline (perf_counter ns, None: not started) for the gate."""

    def __init__(self, src: Source, stop: threading.Event, *, passes: bool,
                 next_due_ns: Callable[[], int | None], depth: int = READ_AHEAD_BATCHES
                 ) -> None:
        self.src = src
        self.kind = src.kind
        self.name = src.name
        self._stop = stop
        self._passes = passes
        self._due = next_due_ns
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self.thread = threading.Thread(target=self._run, name=f"replay-read {src.name}",
                                       daemon=True)
        self.thread.start()

    @property
    def full(self) -> bool:
        return self._q.full() or not self.thread.is_alive()

    def take_skipped(self) -> int:
        return self.src.take_skipped()

    def batches(self) -> Iterator[Any]:
        """The next pass's batches, as the reader thread read them."""
        while not self._stop.is_set():
            try:
                item = self._q.get(timeout=0.1)
            except queue.Empty:
                if not self.thread.is_alive() and self._q.empty():
                    return
                continue
            if item is _PASS_END:
                return
            if isinstance(item, _Failed):
                raise item.error
            yield item

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                read = 0
                it = iter(self.src.batches())
                while True:
                    self._gate()
                    batch = next(it, _PASS_END)
                    if batch is _PASS_END:
                        break
                    read += 1
                    if not self._put(batch):
                        return
                if not self._put(_PASS_END) or not self._passes or not read:
                    return
        except BaseException as exc:  # the consumer raises it after the batches before it
            self._put(_Failed(exc))

    def _gate(self) -> None:
        due = self._due()
        if due is None or self._q.qsize() < self._q.maxsize // 4:
            return
        if due > time.perf_counter_ns():
            wait_until(due + GATE_AFTER_NS, self._stop)

    def _put(self, item: Any) -> bool:
        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False


__all__ = ["GATE_AFTER_NS", "READ_AHEAD_BATCHES", "ReadAhead"]

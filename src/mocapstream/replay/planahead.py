"""The core's planning (read, number, encode) run by a thread, a bounded number of ticks ahead
of the sender, so that a read never delays a send.

A file's next batch can take milliseconds: the CSV child process parses while its reader waits
on the pipe, and a loaded machine deschedules it. Planning in this process (encoding, an MCAP
or a CSV parsed in a thread) holds the GIL, which the sender needs at its deadlines: unless the
queue runs low, each step starts just after a send (``GATE_AFTER_NS``), when it has a whole
frame period to itself. At max speed nothing waits for a deadline and the sender plans itself.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

from .pacing import wait_until

#: Ticks per gated step (one queue item): an encoder chunk, so a step holds one encode at most.
STEP_TICKS = 16
#: Ticks planned ahead (about 2 s at 240 Hz): bounded memory, whatever the file size.
PLAN_AHEAD_TICKS = 512
#: A gated step starts this long after the send it waits for (the send is done by then).
GATE_AFTER_NS = 150_000


class _End:
    pass


class _Failed:
    def __init__(self, error: BaseException) -> None:
        self.error = error


_END = _End()


class PlanAhead:
    """Iterates ``it`` in a thread, up to ``depth`` items ahead, ``step`` items per gated step;
    iterating this gives them in order, then raises the thread's error, if any, after the items
    before it. ``next_due_ns`` gives the next send's deadline (perf_counter ns; None: not
    started). One wake-up per step, not per item: fewer hand-offs of the GIL."""

    def __init__(self, it: Iterator[Any], stop: threading.Event, *,
                 next_due_ns: Callable[[], int | None], depth: int = PLAN_AHEAD_TICKS,
                 step: int = STEP_TICKS) -> None:
        self._it = it
        self._stop = stop
        self._due = next_due_ns
        self._step = max(1, int(step))
        self._q: queue.Queue = queue.Queue(maxsize=max(1, depth // self._step))
        self._items: Iterator[Any] = iter(())
        self.thread = threading.Thread(target=self._run, name="replay-plan", daemon=True)
        self.thread.start()

    @property
    def full(self) -> bool:
        """Whether the queue is full (or nothing more will come): the start can go."""
        return self._q.full() or not self.thread.is_alive()

    def __iter__(self) -> Iterator[Any]:
        return self

    def __next__(self) -> Any:
        item = next(self._items, _END)
        while item is _END and not self._stop.is_set():
            try:
                got = self._q.get(timeout=0.1)
            except queue.Empty:
                continue
            if got is _END:
                raise StopIteration
            if isinstance(got, _Failed):
                raise got.error
            self._items = iter(got)
            item = next(self._items, _END)
        if item is _END:
            raise StopIteration
        return item

    def close(self) -> None:
        """Nothing to do here: the thread ends at the end or with ``stop`` (and closes ``it``
        itself, in its own thread)."""

    def _run(self) -> None:
        items: list = []
        try:
            while not self._stop.is_set():
                self._gate()
                end = False
                for _ in range(self._step):
                    item = next(self._it, _END)
                    if item is _END:
                        end = True
                        break
                    items.append(item)
                step, items = items, []
                if step and not self._put(step):
                    return
                if end:
                    self._put(_END)
                    return
        except BaseException as exc:
            if items:  # what was planned before the error still goes out
                self._put(items)
            self._put(_Failed(exc))
        finally:
            close = getattr(self._it, "close", None)
            if close is not None:
                close()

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


__all__ = ["GATE_AFTER_NS", "PLAN_AHEAD_TICKS", "PlanAhead"]

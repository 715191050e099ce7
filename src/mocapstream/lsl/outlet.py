"""LSL outlets of a record stream: one per avatar, created when the avatar appears.

``Outlets.push(frames)`` takes FRAME_DTYPE batches (any avatars, arrival order) and pushes each
avatar's frames as one chunk, every sample stamped with its receive time on LSL's clock
(``clock.ClockMap``), never the push time. Nothing is dropped here: a chunk goes into liblsl's
outlet, which keeps up to ``max_buffered`` seconds per consumer (docs/LSL.md).

The nominal rate is ``rate`` when given; else it is measured from the avatar's first frames
(frame numbers over receive time, snapped to a common rate within 2 %, else whole Hz) before
the outlet is made: an avatar's frames wait here (counted, ``pending``) until they span
``RATE_WINDOW_S`` of receive time or ``RATE_WINDOW_FRAMES`` frames, or the stream ends.

LSL gives a consumer the samples pushed after it connected, none before: frames pushed while no
consumer is connected are counted (``pushed_without_consumer``). With ``wait_consumer`` S, a new
outlet holds its avatar's frames (counted, ``pending``) until a consumer connects or S seconds
pass, then pushes them with their own receive stamps, so that a LabRecorder already waiting gets
the take from its first frame.
"""

from __future__ import annotations

import ctypes
import itertools
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from .channels import STREAM_TYPE, Element, Layout, describe
from .clock import ClockMap

#: Seconds of samples liblsl keeps per consumer (its ``max_buffered``) before it drops the
#: oldest: a minute covers a LabRecorder that stalls (a disk hiccup) at 10 x 240 Hz x 1241
#: channels (~70 MB a performer), and a consumer gone for longer is gone.
MAX_BUFFERED_S = 60

#: Receive time and frames the rate is measured over, when ``--rate`` is not given.
RATE_WINDOW_S = 0.5
RATE_WINDOW_FRAMES = 240


#: Rates a measured one snaps to when within 2 % (receive jitter over the window): Axis Studio's
#: broadcast rates and the usual camera rates.
COMMON_RATES = (24, 25, 30, 48, 50, 60, 72, 75, 90, 96, 100, 120, 144, 150, 180, 200, 240, 250,
                300, 360, 480, 500, 1000)


def measure_rate(frames: np.ndarray) -> float:
    """Frame rate of a batch from frame numbers over receive time: the nearest of
    ``COMMON_RATES`` within 2 %, else whole Hz (0: unknown)."""
    if len(frames) < 2:
        return 0.0
    span_ns = int(frames["recv_mono_ns"][-1]) - int(frames["recv_mono_ns"][0])
    if span_ns <= 0 or not frames["recv_mono_ns"][0]:
        return 0.0
    numbers = frames["frame"]
    if numbers[0] >= 0 and numbers[-1] > numbers[0]:
        count = int(numbers[-1] - numbers[0])
    else:
        count = len(frames) - 1
    rate = count / (span_ns / 1e9)
    near = min(COMMON_RATES, key=lambda r: abs(r - rate))
    return float(near) if abs(near - rate) <= 0.02 * near else float(round(rate))


def source_id(source: str, wire_format: str, avatar: int, layout: Layout) -> str:
    """Stable across restarts: the same source, format, avatar and channels give the same id,
    so LabRecorder and inlets reconnect to a restarted outlet."""
    return f"mocapstream {source} {wire_format} avatar {avatar} {layout.digest()}"


def build_xml(parent: Any, elements: list[Element]) -> None:
    """The desc as data (``channels.describe``) into a pylsl XMLElement."""
    for tag, value in elements:
        if isinstance(value, str):
            parent.append_child_value(tag, value)
        else:
            build_xml(parent.append_child(tag), value)


class _Avatar:
    __slots__ = ("frames", "name", "opened_ns", "outlet", "pending", "pushed", "rate", "sid",
                 "unheard", "waiting")

    def __init__(self) -> None:
        self.outlet: Any = None
        self.opened_ns = 0
        self.waiting = False  # open, holding frames until a consumer connects (wait_consumer)
        self.unheard = 0  # frames pushed while no consumer was connected
        self.pending: list[np.ndarray] = []
        self.pushed = 0
        self.frames = 0
        self.rate = 0.0
        self.name = ""
        self.sid = ""


class Outlets:
    """One LSL outlet per avatar of a record stream (docs/LSL.md)."""

    def __init__(
        self,
        layout: Layout,
        *,
        prefix: str = "mocapstream",
        source: str = "",
        wire_format: str = "",
        rate: float | None = None,
        max_buffered: int = MAX_BUFFERED_S,
        names: Callable[[int], str] | None = None,
        software: str = "",
        wait_consumer: float = 0.0,
    ) -> None:
        from ._pylsl import cdll, load

        self._pylsl = load("mocapstream lsl")
        self._push = cdll(self._pylsl).lsl_push_chunk_ftnp
        self.layout = layout
        self.prefix = prefix
        self.source = source
        self.wire_format = wire_format
        self.rate = rate
        self.max_buffered = int(max_buffered)
        self.names = names or (lambda avatar: "")
        self.software = software
        self.wait_consumer = float(wait_consumer)
        self.clock = ClockMap.measure(self._pylsl.local_clock)
        self._avatars: dict[int, _Avatar] = {}
        self._lock = threading.Lock()  # push/poll/flush may run in a worker thread, stats not
        self.chunks = 0
        self.closed = False

    # -- pushing -------------------------------------------------------------------------------
    def push(self, frames: np.ndarray) -> None:
        """Push a FRAME_DTYPE batch: per avatar one chunk, in arrival order within the avatar."""
        if not len(frames):
            return
        with self._lock:
            self._push_batch(frames)

    def _push_batch(self, frames: np.ndarray) -> None:
        avatars = frames["avatar"]
        first = int(avatars[0])
        if (avatars == first).all():
            self._push_avatar(first, frames)
            return
        order = np.argsort(avatars, kind="stable")  # arrival order within each avatar
        frames = frames[order]
        avatars = frames["avatar"]
        cuts = [0, *(np.flatnonzero(avatars[1:] != avatars[:-1]) + 1).tolist(), len(frames)]
        runs = [(int(avatars[a]), a, b) for a, b in itertools.pairwise(cuts)]
        steady = all((st := self._avatars.get(a)) is not None and st.outlet is not None
                     and not st.waiting for a, _, _ in runs)
        if not steady:  # an avatar new, measuring its rate or waiting: one at a time
            for a, lo, hi in runs:
                self._push_avatar(a, frames[lo:hi])
            return
        # every outlet open: the samples of all avatars in one conversion, a chunk per avatar
        samples = self.layout.to_samples(frames)
        stamps = self._stamps(frames)
        for a, lo, hi in runs:
            st = self._avatars[a]
            st.frames += hi - lo
            self._push_samples(st, samples[lo:hi], stamps[lo:hi])

    def _push_avatar(self, avatar: int, frames: np.ndarray) -> None:
        if self.closed:
            raise RuntimeError("the outlets are closed")
        st = self._avatars.get(avatar)
        if st is None:
            st = self._avatars[avatar] = _Avatar()
        st.frames += len(frames)
        if st.outlet is None:
            st.pending.append(frames.copy())
            held = np.concatenate(st.pending) if len(st.pending) > 1 else st.pending[0]
            st.pending = [held]
            span = int(held["recv_mono_ns"][-1]) - int(held["recv_mono_ns"][0])
            if (self.rate is None and span < RATE_WINDOW_S * 1e9
                    and len(held) < RATE_WINDOW_FRAMES):
                return
            self._open(avatar, st)
            return
        if st.waiting:
            st.pending.append(frames.copy())
            self._release(st)
            return
        self._send(st, frames)

    def _release(self, st: _Avatar, *, wait: bool = False) -> None:
        """Push the held frames once a consumer is connected or ``wait_consumer`` is over
        (``wait``: block for the rest of it, the stream having ended)."""
        left = self.wait_consumer - (time.monotonic_ns() - st.opened_ns) / 1e9
        if wait and left > 0:
            st.outlet.wait_for_consumers(left)
        elif left > 0 and not st.outlet.have_consumers():
            return
        st.waiting = False
        if st.pending:
            held = np.concatenate(st.pending)
            st.pending = []
            self._send(st, held)

    def poll(self) -> None:
        """Release held frames whose consumer came (or whose wait ended) between pushes."""
        with self._lock:
            for st in self._avatars.values():
                if st.waiting:
                    self._release(st)

    def _open(self, avatar: int, st: _Avatar) -> None:
        held = np.concatenate(st.pending) if st.pending else None
        st.pending = []
        st.rate = float(self.rate) if self.rate is not None else (
            measure_rate(held) if held is not None else 0.0)
        pylsl = self._pylsl
        st.name = self.names(avatar) or ""
        st.sid = source_id(self.source, self.wire_format, avatar, self.layout)
        info = pylsl.StreamInfo(
            f"{self.prefix} {st.name or avatar}", STREAM_TYPE, len(self.layout), st.rate,
            "float32", st.sid,
        )
        build_xml(info.desc(), describe(
            self.layout, avatar=avatar, avatar_name=st.name, source=self.source,
            wire_format=self.wire_format, software=self.software,
        ))
        # max_buffered is in seconds at a nominal rate, in hundreds of samples without one
        st.outlet = pylsl.StreamOutlet(info, 0, self.max_buffered)
        st.opened_ns = time.monotonic_ns()
        if self.wait_consumer > 0:
            st.waiting = True
            st.pending = [] if held is None else [held]
            self._release(st)
        elif held is not None:
            self._send(st, held)

    def _stamps(self, frames: np.ndarray) -> np.ndarray:
        return self.clock.to_lsl(frames["recv_mono_ns"])

    def _send(self, st: _Avatar, frames: np.ndarray) -> None:
        self._push_samples(st, self.layout.to_samples(frames), self._stamps(frames))

    def _push_samples(self, st: _Avatar, samples: np.ndarray, stamps: np.ndarray) -> None:
        # liblsl's own call with both arrays by pointer (pylsl's push_chunk copies a stamp list)
        code = self._push(
            st.outlet.obj,
            ctypes.c_void_p(samples.ctypes.data),
            ctypes.c_ulong(samples.size),
            ctypes.c_void_p(stamps.ctypes.data),
            ctypes.c_int(1),
        )
        if code:
            from pylsl.util import handle_error  # an error code liblsl returned: raise it

            handle_error(code)
        if not st.outlet.have_consumers():
            st.unheard += len(samples)
        st.pushed += len(samples)
        self.chunks += 1

    def flush(self, *, wait: bool = True) -> None:
        """The source ended: open the outlets still measuring their rate, push what they hold
        (``wait``: waiting out ``wait_consumer`` first, which blocks; else at once)."""
        with self._lock:
            for avatar, st in self._avatars.items():
                if st.outlet is None and st.pending:
                    self._open(avatar, st)
                if st.waiting:
                    if not wait:
                        self.wait_consumer = 0.0
                    self._release(st, wait=wait)

    # -- facts ---------------------------------------------------------------------------------
    def outlets(self) -> dict[int, Any]:
        with self._lock:
            return {a: st.outlet for a, st in self._avatars.items() if st.outlet is not None}

    def stats(self) -> dict:
        with self._lock:
            return self._stats()

    def _stats(self) -> dict:
        per = {
            str(a): {
                "name": st.name,
                "source_id": st.sid,
                "rate_hz": st.rate,
                "frames": st.frames,
                "pushed": st.pushed,
                "pending": sum(len(p) for p in st.pending),
                "pushed_without_consumer": st.unheard,
                "consumers": bool(st.outlet is not None and st.outlet.have_consumers()),
            }
            for a, st in self._avatars.items()
        }
        return {
            "outlets": sum(1 for st in self._avatars.values() if st.outlet is not None),
            "channels": len(self.layout),
            "pushed": sum(st.pushed for st in self._avatars.values()),
            "pending": sum(p["pending"] for p in per.values()),
            "pushed_without_consumer": sum(st.unheard for st in self._avatars.values()),
            "chunks": self.chunks,
            "max_buffered_s": self.max_buffered,
            "clock": self.clock.as_dict(),
            "per_avatar": per,
        }

    def close(self) -> None:
        """Close every outlet (inlets see the stream end)."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            for st in self._avatars.values():
                st.outlet = None  # the last reference: liblsl destroys the outlet


__all__ = ["MAX_BUFFERED_S", "Outlets", "build_xml", "measure_rate", "source_id"]

"""An LSL ``MoCap`` stream back into records: the source ``record --lsl`` and ``listen --lsl``
read instead of a receiver (``await read(n, timeout)``, ``stats()``, ``close()``, as a ZeroMQ
subscription).

Values are mapped by the channel labels of the stream's ``desc`` (``channels.parse_label``), so
any stream labelled as ours works, not only a mocapstream outlet; values it lacks are NaN and
Lost ``LOST_UNKNOWN``, never 0. With the two frame-number channels, gaps, duplicates and
restarts are counted as ``listen`` counts them (``framenumbers``); without them frame numbers
are -1 (unnumbered) and nothing is counted. ``recv_mono_ns`` is the sample's LSL time stamp on
this machine's clock (``clock.ClockMap``): as it is for a stream of this host, plus liblsl's
``time_correction()`` (measured at open and every ``CORRECTION_INTERVAL_S``) for another host's.
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time
import xml.etree.ElementTree as ET
from typing import Any

import numpy as np

from ..errors import MocapstreamError
from ..framenumbers import FrameNumbers
from ..record import FRAME_DTYPE, LOST_UNKNOWN
from ..skeleton import SKELETONS
from .channels import STREAM_TYPE, Layout
from .clock import ClockMap

#: Seconds to find the stream before giving up.
RESOLVE_TIMEOUT_S = 10.0
#: Seconds of samples liblsl keeps for this inlet while the recorder is slow (``max_buflen``).
MAX_BUFLEN_S = 60
#: How often another host's clock offset is measured again.
CORRECTION_INTERVAL_S = 5.0

_DTYPES = {1: np.float32, 2: np.float64, 4: np.int32, 5: np.int16, 6: np.int8, 7: np.int64}


class InletError(MocapstreamError):
    """No stream matched, or the stream is not one we can map; the message is one line."""


def predicate(name_or_query: str) -> str:
    """An XPath predicate for liblsl's resolver: a query as given (``type='MoCap' and
    starts-with(name,'mocapstream')``), else a stream whose name or source_id is the text."""
    text = name_or_query.strip()
    if any(c in text for c in "=()'\""):
        return text
    return f"name='{text}' or source_id='{text}'"


def _desc_facts(xml: str) -> dict:
    root = ET.fromstring(xml)
    labels = [c.findtext("label") or "" for c in root.findall("desc/channels/channel")]
    return {
        "labels": labels,
        "skeleton": root.findtext("desc/setup/skeleton/name") or "axis-studio",
        "avatar": root.findtext("desc/mocapstream/avatar"),
        "avatar_name": root.findtext("desc/mocapstream/avatar_name") or "",
    }


class Inlet:
    """One LSL stream as a source of FRAME_DTYPE batches."""

    def __init__(self, name_or_query: str, *, timeout: float = RESOLVE_TIMEOUT_S,
                 max_buflen: int = MAX_BUFLEN_S) -> None:
        from ._pylsl import load

        self._pylsl = load("mocapstream --lsl")
        self.query = predicate(name_or_query)
        self.timeout = float(timeout)
        self.max_buflen = int(max_buflen)
        self._inlet: Any = None
        self._lock = threading.Lock()
        self._closed = False
        self.numbers = FrameNumbers()
        self.received = 0
        self.lost_known = self.lost_flagged = 0  # segment-frames with a Lost flag, flagged 1
        self.unmapped: list[str] = []
        self.clock = ClockMap()
        self.correction = 0.0
        self._corrected_at = 0.0
        self.same_host = True

    # -- opening -------------------------------------------------------------------------------
    def open(self) -> None:
        """Resolve, connect, read the desc (blocking: call it in a thread)."""
        pylsl = self._pylsl
        found = pylsl.resolve_bypred(self.query, 1, self.timeout)
        if not found:
            raise InletError(
                f"no LSL stream matches {self.query!r} within {self.timeout:g} s (is the outlet "
                "running on this network? a query must be valid XPath: liblsl matches nothing "
                "for one that is not)")
        info = found[0]
        inlet = pylsl.StreamInlet(info, max_buflen=self.max_buflen, recover=True)
        full = inlet.info(timeout=self.timeout)
        dtype = _DTYPES.get(int(full.channel_format()))
        if dtype is None:
            raise InletError(f"LSL stream {full.name()!r} carries strings, not values")
        facts = _desc_facts(full.as_xml())
        skeleton = SKELETONS.get(facts["skeleton"], SKELETONS["axis-studio"])
        layout, cols = Layout.from_labels(facts["labels"], skeleton)
        if not cols:
            raise InletError(
                f"LSL stream {full.name()!r} (type {full.type()!r}) has no channel mocapstream "
                "can map: labels like RightForeArm_JointPosi_X in desc/channels (docs/LSL.md)")
        self.unmapped = [lab for i, lab in enumerate(facts["labels"]) if i not in set(cols)]
        self.layout, self._cols = layout, np.asarray(cols, np.intp)
        self.channels = full.channel_count()
        self._buf = np.empty((1024, self.channels), dtype)
        self.avatar = int(facts["avatar"]) if (facts["avatar"] or "").isdigit() else 0
        self.name = facts["avatar_name"] or full.name()
        self.stream_name = full.name()
        self.stream_type = full.type()
        self.source_id = full.source_id()
        self.rate = full.nominal_srate()
        self.same_host = full.hostname() == socket.gethostname()
        self.clock = ClockMap.measure(pylsl.local_clock)
        self._wall_offset = time.time_ns() - time.monotonic_ns()
        inlet.open_stream(timeout=self.timeout)
        self._inlet = inlet
        self._correct(force=True)

    def _correct(self, *, force: bool = False) -> None:
        if self.same_host:
            return
        now = time.monotonic()
        if force or now - self._corrected_at >= CORRECTION_INTERVAL_S:
            try:
                self.correction = self._inlet.time_correction(timeout=2.0)
            except Exception:  # a timeout: keep the last offset, measure again later
                pass
            self._corrected_at = now

    async def __aenter__(self) -> Inlet:
        await asyncio.to_thread(self.open)
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    # -- reading -------------------------------------------------------------------------------
    def pull(self, n: int = 1024, timeout: float = 0.2) -> np.ndarray:
        """Up to ``n`` frames, waiting at most ``timeout`` s for the first (blocking)."""
        with self._lock:
            if self._closed or self._inlet is None:
                return np.empty(0, FRAME_DTYPE)
            buf = self._buf[: max(1, min(int(n), len(self._buf)))]
            _, stamps = self._inlet.pull_chunk(timeout=timeout, max_samples=len(buf),
                                               dest_obj=buf)
            k = len(stamps)
            if not k:
                return np.empty(0, FRAME_DTYPE)
            self._correct()
            values = buf[:k][:, self._cols]
            frames = self.layout.to_frames(values, avatar=self.avatar)
            mono = self.clock.to_mono_ns(np.asarray(stamps, np.float64) + self.correction)
            frames["recv_mono_ns"] = mono
            frames["recv_wall_ns"] = mono + self._wall_offset
            self.received += k
            if self.layout.has_frame_numbers:
                self.numbers.note_many(frames["frame"].tolist())
            lost = frames["lost"]
            known = int((lost != LOST_UNKNOWN).sum())
            if known:
                self.lost_known += known
                self.lost_flagged += int((lost == 1).sum())
            return frames

    async def read(self, n: int = 1024, timeout: float | None = None) -> np.ndarray:
        """1..n frames; ``TimeoutError`` when ``timeout`` s pass with none; empty once closed."""
        loop = asyncio.get_running_loop()
        deadline = None if timeout is None else loop.time() + timeout
        while not self._closed:
            wait = 0.2 if deadline is None else min(0.2, max(0.0, deadline - loop.time()))
            frames = await asyncio.to_thread(self.pull, n, wait)
            if len(frames) or self._closed:
                return frames
            if deadline is not None and loop.time() >= deadline:
                raise TimeoutError(f"no frame within {timeout} s")
        return np.empty(0, FRAME_DTYPE)

    # -- facts ---------------------------------------------------------------------------------
    def stats(self) -> dict:
        """In a ZeroMQ subscription's shape (``avatars``), so the recorder's summary reads it."""
        c = self.numbers
        per = {
            "name": getattr(self, "name", ""),
            "received": self.received,
            "gaps": c.gaps,
            "duplicates": c.duplicates,
            "reordered": c.reordered,
            "restarts": c.restarts,
            "dropped": 0,
            "last_frame": c.last_frame,
            "lost_pct": (round(100.0 * self.lost_flagged / self.lost_known, 3)
                         if self.lost_known else None),
        }
        return {
            "avatars": {getattr(self, "avatar", 0): per} if self._inlet is not None else {},
            "gaps": c.gaps,
            "dropped": 0,
            "malformed": 0,
            "malformed_by_kind": {},
            "lsl": {
                "stream": getattr(self, "stream_name", ""),
                "type": getattr(self, "stream_type", STREAM_TYPE),
                "source_id": getattr(self, "source_id", ""),
                "nominal_srate": getattr(self, "rate", 0.0),
                "mapped_channels": len(getattr(self, "_cols", ())),
                "unmapped_channels": len(self.unmapped),
                "frame_numbers": bool(getattr(self, "layout", None)
                                      and self.layout.has_frame_numbers),
                "same_host": self.same_host,
                "time_correction_s": self.correction,
            },
        }

    def close(self) -> None:
        self._closed = True
        with self._lock:
            if self._inlet is not None:
                self._inlet.close_stream()
                self._inlet = None


__all__ = ["CORRECTION_INTERVAL_S", "MAX_BUFLEN_S", "RESOLVE_TIMEOUT_S", "Inlet", "InletError",
           "predicate"]

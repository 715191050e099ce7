"""The replay server: streams captures as Axis Studio would broadcast them, so that everything
runs without a suit.

A thin shell around the pure core (``ticks.ReplayTicks``): the core plans ticks (reads,
numbers, encodes), a thread runs that planning a bounded number of ticks ahead
(``planahead``: a read never delays a send, and each step starts just after a send), and the
sending thread waits for each tick's deadline on an absolute schedule (``pacing``), has the
core fault and count it, and writes its packets to the UDP target (``net``) and to every TCP
client (``tcp_fanout``, whose clients the event loop accepts). At max speed the sending thread
plans itself (nothing waits for a deadline there).
``summary()["expected"]`` is what a receiver counts under docs/RECEIVER.md's rule.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..codecs import FORMATS
from ..codecs.registry import skeleton_for
from ..quat import check_order
from ..skeleton import Skeleton
from ..skeleton import get as get_skeleton
from .errors import ReplayError, StartTimeError
from .faults import EXPECTED_KINDS, FAULT_KINDS, FaultConfig
from .net import UdpTarget
from .pacing import JitterStats, choose_rate, wait_until
from .packets import BVH_FORMATS, Packetizer, check_format
from .planahead import PlanAhead
from .seek import StartRule, seek
from .sources import BATCH_FRAMES, DEFAULT_RATE_HZ, CaptureError, Source, open_sources
from .tcp_fanout import TCP_CLIENT_BUFFER, TcpFanout
from .ticks import CHUNK_TICKS, MAX_SPEED_CHUNK, Planned, ReplayTicks

#: Longest wait for the planning thread to fill its queue before the first frame.
PREFILL_S = 0.3

_UNSET: Any = object()


def _captures(captures: Any) -> list:
    if isinstance(captures, (str, os.PathLike, np.ndarray)):
        return [captures]
    out = list(captures)
    if not out:
        raise ValueError("no capture to replay")
    return out


class ReplayServer:
    """Streams one or more captures (paths of CSV / .csv.gz / MCAP / BVH files, or FRAME_DTYPE
    arrays) to a UDP target and/or to TCP clients; capture ``k`` goes out as avatar ``k``.

    Use as ``async with ReplayServer(...) as server: await server.wait_done()``. Opening reads
    and checks every capture's first batch and binds the sockets, so a capture that does not
    parse, a port in use or a host that does not resolve raise (``CsvFormatError``,
    ``CaptureError``, ``ReplayError``) before anything is sent.

    ``udp`` defaults to 127.0.0.1:7012 (Axis Studio's broadcast port) unless ``tcp_listen`` is
    given. ``fps`` overrides the capture's rate (from recorded receive times, a BVH file's Frame
    Time, or a rate in a CSV's file name such as ``walk-60hz.csv.gz``; else 60 Hz, with a note:
    ``summary()["rate_origin"]`` says which; receive times give the rate of a stream recorded
    without frame numbers too, see ``sources.infer_rate``). ``avatar_names`` per capture
    (default: an MCAP's recorded name, else none). ``start`` is the
    first frame number to send (BVH files: frame position), ``frames`` how many frames per
    performer, ``duration`` seconds of schedule. ``wait_for_clients`` holds the start until that
    many TCP clients are connected (tests, and scripts that must not miss the start).
    A damaged MCAP chunk stops the replay with ``McapFormatError`` unless ``skip_damaged``: then
    it is skipped and ``summary()["damaged"]`` counts it.
    ``skeleton``: the segment order BVH from records goes out in; None (default) is the format's
    own (``codecs.registry.skeleton_for``: legacy for bvh-legacy, bvh-string, calc-legacy). A BVH
    file goes out with the skeleton its joint names say and the rotation order its CHANNELS say; a
    ``skeleton`` or ``rotation_order`` that contradicts them is refused (``BvhSettingsError``).
    ``rotation_order``: the Euler order of BVH from records (default YXZ).
    ``summary()["sent_as"]`` says, per capture, which skeleton and rotation order went out.
    ``start_time`` (s) starts each capture at its first frame at or after that time from its
    own first frame: by receive times where the capture has them (``recv_mono_ns``, else
    ``recv_wall_ns``), else by position at the capture's rate. A capture that ends before it
    raises ``StartTimeError`` on opening, before anything is sent. ``progress()`` says where
    the replay is. TCP clients' remote commands (MocapApi's) are answered (``replay.control``);
    ``record_dir`` is where StartRecored records the server's take (None: refused): every
    packet streamed until StopRecored from any client or the end of the replay, whoever is
    connected (``recording()`` says how far it is); ``summary()["tcp"]["commands"]`` counts
    every command and reply, and lists the takes.
    """

    def __init__(
        self,
        captures: Any,
        *,
        udp: tuple[str, int] | None = _UNSET,
        tcp_listen: tuple[str, int] | None = None,
        format: str = "calc",
        fps: float | None = None,
        speed: float = 1.0,
        max_speed: bool = False,
        loop: bool = False,
        loop_frames: str = "continue",
        start: int | None = None,
        start_time: float | None = None,
        frames: int | None = None,
        duration: float | None = None,
        faults: FaultConfig | None = None,
        skeleton: Skeleton | str | None = None,
        rotation_order: str | None = None,
        avatar_names: Sequence[str] | None = None,
        wait_for_clients: int = 0,
        tcp_client_buffer: int = TCP_CLIENT_BUFFER,
        tcp_stall_s: float | None = 10.0,
        skip_damaged: bool = False,
        record_dir: str | os.PathLike[str] | None = None,
    ) -> None:
        self._captures = _captures(captures)
        if udp is _UNSET:
            udp = None if tcp_listen is not None else ("127.0.0.1", 7012)
        if udp is None and tcp_listen is None:
            raise ValueError("nowhere to send: give udp=(host, port) and/or tcp_listen=")
        self.udp = udp
        self.tcp_listen = tcp_listen
        self.format = check_format(format)
        if fps is not None and not fps > 0:
            raise ValueError(f"fps must be positive, got {fps!r}")
        if not speed > 0:
            raise ValueError(f"speed must be positive, got {speed!r}")
        if loop_frames not in ("continue", "restart"):
            raise ValueError(f"loop_frames must be 'continue' or 'restart', got {loop_frames!r}")
        if frames is not None and frames < 0:
            raise ValueError(f"frames must not be negative, got {frames!r}")
        if duration is not None and duration < 0:
            raise ValueError(f"duration must not be negative, got {duration!r}")
        if start_time is not None and not start_time >= 0:
            raise ValueError(f"start time must not be negative, got {start_time!r}")
        self.fps = fps
        self.speed = float(speed)
        self.max_speed = bool(max_speed)
        self.loop = bool(loop)
        self.loop_frames = loop_frames
        self.start = start
        self.start_time = start_time
        #: per source: where ``start_time`` falls (``seek.StartRule``)
        self._start_rules: list[StartRule] = []
        #: per source: frames it holds (None: not known, or not yet counted)
        self._lengths: list[int | None] = []
        self._skips: list[int] = []  # per source: frames before the start time
        self.frames = frames
        self.duration = duration
        self.faults = faults or FaultConfig()
        #: as asked (None: a BVH file's own, else the format's: ``codecs.registry.skeleton_for``)
        self._skeleton_asked = None if skeleton is None else get_skeleton(skeleton)
        self.skeleton = skeleton_for(self.format, skeleton)
        self._order_asked = None if rotation_order is None else check_order(rotation_order)
        #: the Euler order BVH from records goes out in (BVH files: their own)
        self.rotation_order = self._order_asked or "YXZ"
        self.avatar_names = list(avatar_names or [])
        self.wait_for_clients = int(wait_for_clients)
        self.tcp_client_buffer = int(tcp_client_buffer)
        self.tcp_stall_s = tcp_stall_s
        #: where StartRecored from a TCP client records its take (None: recording refused)
        if record_dir is not None and not os.fspath(record_dir):  # Path("") would be "."
            raise ValueError("record_dir must not be empty (give '.' for this directory)")
        self.record_dir = None if record_dir is None else Path(record_dir)
        if self.record_dir is not None and not self.record_dir.is_dir():
            raise ReplayError(f"--record-dir {self.record_dir}: not a directory")
        #: damaged MCAP chunks skipped (``skip_damaged``), by (path, offset); else they raise
        self.damaged: dict | None = {} if skip_damaged else None

        self.sources: list[Source] = []
        self.rate_hz: float | None = None
        self.rate_origin: str | None = None
        self.notes: list[str] = []
        self._packetizers: list[Packetizer] = []
        self._ahead: PlanAhead | None = None
        self._next_due_ns: int | None = None
        self._udp: UdpTarget | None = None
        self._tcp: TcpFanout | None = None
        self._core: ReplayTicks | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._done: asyncio.Future | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._error: BaseException | None = None
        self._jitter = JitterStats()
        self._packets = 0
        self._bytes = 0
        self._t_first: int | None = None
        self._t_last: int | None = None
        self._ended = "running"
        self._ending: asyncio.Future | None = None  # the take closing at the stream's end

    # --- lifecycle ------------------------------------------------------------------------

    async def __aenter__(self) -> ReplayServer:
        self._loop = asyncio.get_running_loop()
        self._done = self._loop.create_future()
        try:
            await asyncio.to_thread(self._open_sources)
            self._open_sockets()
        except BaseException:
            self._close_all()
            raise
        self._core = ReplayTicks(
            self.sources, self._packetizers, rate_hz=float(self.rate_hz or DEFAULT_RATE_HZ),
            speed=self.speed, loop=self.loop, loop_frames=self.loop_frames, start=self.start,
            frames=self.frames, duration=None if self.max_speed else self.duration,
            faults=self.faults, start_rules=self._start_rules or None,
            chunk=MAX_SPEED_CHUNK if self.max_speed else CHUNK_TICKS)
        if self._tcp is not None:
            self._tcp.start(self._loop)
        t = threading.Thread(target=self._send, name="replay-sender", daemon=True)
        self._threads.append(t)
        t.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        self._stop.set()
        if self._tcp is not None:
            await self._tcp.stop_accepting()
        for t in self._threads:
            await asyncio.to_thread(t.join)
        if self._tcp is not None and self._tcp.takes is not None:  # a complete file, off the loop
            await self._tcp.takes.wait_closed("the server stopped")
        if self._ending is not None:
            with contextlib.suppress(Exception):
                await self._ending
        self._close_all()

    def _close_all(self) -> None:
        for src in self.sources:
            src.close()
        if self._tcp is not None:
            self._tcp.close()
        if self._udp is not None:
            self._udp.close()

    async def wait_done(self, timeout: float | None = None) -> dict:
        """Wait until every frame is sent (never, with ``loop``); returns ``summary()``.

        Raises the reader's error when a capture turned out bad further on.
        """
        assert self._done is not None, "use the server as `async with`"
        await asyncio.wait_for(asyncio.shield(self._done), timeout)
        if self._error is not None:
            raise self._error
        return self.summary()

    @property
    def done(self) -> bool:
        return self._done is not None and self._done.done()

    @property
    def tcp_address(self) -> tuple[str, int] | None:
        """The listening socket's actual (host, port), e.g. the port chosen for port 0."""
        return None if self._tcp is None else self._tcp.address

    @property
    def udp_target(self) -> tuple[str, int] | None:
        return None if self._udp is None else self._udp.target

    @property
    def clients(self) -> int:
        return 0 if self._tcp is None else self._tcp.open_clients

    def recording(self) -> dict | None:
        """The take being recorded (``take``, ``path``, ``frames`` written so far, ``dropped``,
        ``queued``), or None."""
        takes = None if self._tcp is None else self._tcp.takes
        rec = None if takes is None else takes.recorder
        if rec is None:
            return None
        return {"take": takes.take, "path": str(rec.path), "frames": rec.frames,
                "dropped": rec.dropped, "queued": rec.queued}

    @property
    def _ticks(self) -> int:
        return 0 if self._core is None else self._core.ticks

    @property
    def _loops(self) -> int:
        return 0 if self._core is None else self._core.loops

    # --- opening --------------------------------------------------------------------------

    def _skeleton_of(self, src: Any) -> Skeleton:
        """The skeleton records of ``src`` go out with: the option, else the one the capture
        says its segments follow (a CSV's header, an MCAP's session), else the format's."""
        if self._skeleton_asked is not None:
            return self._skeleton_asked
        own = src.info.get("skeleton") if src.kind == "records" else None
        return get_skeleton(own) if own else self.skeleton

    def _open_sources(self) -> None:
        for capture in self._captures:
            self.sources.extend(open_sources(
                capture, batch_frames=MAX_SPEED_CHUNK if self.max_speed else BATCH_FRAMES,
                damage=self.damaged, bvh_skeleton=self._skeleton_asked,
                bvh_rotation_order=self._order_asked))
        kinds = {s.kind for s in self.sources}
        if "poses" in kinds and not FORMATS[self.format].poses:
            bvh = next(s.name for s in self.sources if s.kind == "poses")
            raise CaptureError(
                f"{bvh}: a BVH motion file holds joint rotations only: it replays as "
                f"{', '.join(BVH_FORMATS)}, not {self.format}"
            )
        self.rate_hz, self.rate_origin, notes = choose_rate(self.sources, self.fps,
                                                            DEFAULT_RATE_HZ)
        self.notes.extend(notes)
        self._packetizers = [
            Packetizer(self.format, skeleton=self._skeleton_of(src),
                       rotation_order=self.rotation_order,
                       avatar_name=self.avatar_names[k] if k < len(self.avatar_names)
                       else src.info.get("avatar_name", ""))
            for k, src in enumerate(self.sources)
        ]
        # Encode one frame of each capture now: an encoder that rejects the data fails here.
        for k, src in enumerate(self.sources):
            if src.kind == "records" and src.first is not None:
                self._packetizers[k].records(src.first[:1].copy())
        if self.start_time is not None:
            for src in self.sources:
                rule, skip = seek(src, self.start_time, float(self.rate_hz or DEFAULT_RATE_HZ))
                self._start_rules.append(rule)
                self._skips.append(skip)
        self._lengths = [None] * len(self.sources)
        threading.Thread(target=self._count, name="replay-count", daemon=True).start()

    def _count(self) -> None:
        """Frames in each capture, for ``progress()`` (CSV lines are read in full: a thread)."""
        from .sources import count_frames

        for k, src in enumerate(list(self.sources)):
            if self._stop.is_set():
                return
            self._lengths[k] = count_frames(src)

    def _open_sockets(self) -> None:
        if self.udp is not None:
            self._udp = UdpTarget(*self.udp)
        if self.tcp_listen is not None:
            from .control import ClientControl, Takes

            fmt = self.format
            self._tcp = TcpFanout(*self.tcp_listen, client_buffer=self.tcp_client_buffer,
                                  stall_s=self.tcp_stall_s,
                                  control=lambda c: ClientControl(c, fmt, takes))
            takes = self._tcp.takes = Takes(fmt, self.record_dir, self._tcp)
            self._tcp.open()

    # --- the sending thread ---------------------------------------------------------------

    def _next(self, planned: Any) -> Planned | None:
        """The next planned tick (read + encode); None at the end or on a reader's error."""
        try:
            return next(planned)
        except StopIteration:
            return None
        except Exception as exc:  # a reader's error further on: stop with its message
            self._error = exc
            return None

    def _wait_for_clients(self) -> bool:
        tcp = self._tcp
        while tcp is not None and tcp.take_new() < self.wait_for_clients:
            if self._stop.wait(0.01):
                return False
        return True

    def _wait_prefill(self) -> bool:
        """Let the planning thread fill its queue (at most ``PREFILL_S``) before the clock
        starts, so that its start-up burst does not compete with the first sends."""
        end = time.monotonic() + PREFILL_S
        ahead = self._ahead
        while ahead is not None and not ahead.full and time.monotonic() < end:
            if self._stop.wait(0.005):
                return False
        return True

    def _send(self) -> None:
        core = self._core
        assert core is not None
        planned: Any = core.plan()
        if not self.max_speed:  # paced: plan ahead in a thread, so a read never delays a send
            planned = self._ahead = PlanAhead(planned, self._stop,
                                              next_due_ns=lambda: self._next_due_ns)
            self._threads.append(planned.thread)  # close() joins it after this thread
        udp, tcp, stop, jitter = self._udp, self._tcp, self._stop, self._jitter
        sock = addr = None
        if udp is not None:
            sock, addr = udp.sock, udp.addr
        paced = not self.max_speed
        max_ns = None if paced or self.duration is None else self.duration * 1e9
        packets = nbytes = 0
        try:
            ready = self._wait_for_clients() and self._wait_prefill()
            p = self._next(planned) if ready else None
            t0 = self._t_first = time.perf_counter_ns()
            while p is not None and not stop.is_set():
                if tcp is not None:
                    tcp.take_new()
                if paced:
                    due = self._next_due_ns = t0 + core.offset_ns(core.ticks)
                    now = wait_until(due, stop)
                    if stop.is_set():
                        break
                    jitter.add(now - due)
                elif max_ns is not None and time.perf_counter_ns() - t0 >= max_ns:
                    self._ended = "duration"
                    break
                for packet in core.apply(p).packets:
                    packets += 1
                    nbytes += len(packet)
                    if sock is not None:
                        try:
                            sock.sendto(packet, addr)
                        except OSError:
                            udp.send_errors += 1  # type: ignore[union-attr]
                    if tcp is not None:
                        tcp.push(packet)
                self._t_last = time.perf_counter_ns()
                self._packets, self._bytes = packets, nbytes
                p = self._next(planned)
            if self._error is not None:
                self._ended = "error"
            elif p is None and core.ended is not None:
                self._ended = core.ended
            self._emit_all(core.flush())
            self._drain_clients()
        except BaseException as exc:  # never die silently: wait_done() raises it
            self._error = exc
            self._ended = "error"
        finally:
            planned.close()
            if stop.is_set() and self._ended == "running":
                self._ended = "stopped"
            if self._loop is not None and self._done is not None:
                with contextlib.suppress(RuntimeError):
                    self._loop.call_soon_threadsafe(self._set_done)

    def _emit_all(self, packets: list[bytes]) -> None:
        for packet in packets:
            self._packets += 1
            self._bytes += len(packet)
            if self._udp is not None:
                try:
                    self._udp.sock.sendto(packet, self._udp.addr)
                except OSError:
                    self._udp.send_errors += 1
            if self._tcp is not None:
                self._tcp.push(packet)

    def _set_done(self) -> None:
        """The sending thread ended (the event loop): nothing more is streamed, so a take being
        recorded ends too; done once its file is complete."""
        takes = None if self._tcp is None else self._tcp.takes
        if takes is not None and takes.recorder is not None and self._ending is None:
            self._ending = asyncio.ensure_future(self._end_take(takes))
            return
        self._resolve_done()

    async def _end_take(self, takes: Any) -> None:
        try:
            await takes.wait_closed("the server stopped" if self._stop.is_set()
                                    else f"the replay ended ({self._ended})")
        finally:
            self._resolve_done()

    def _resolve_done(self) -> None:
        if self._done is not None and not self._done.done():
            self._done.set_result(None)

    def _drain_clients(self, timeout: float = 1.0) -> None:
        """Give clients that lag a moment to take what is pending (bounded: never hangs)."""
        tcp = self._tcp
        end = time.monotonic() + timeout
        while tcp is not None and tcp.busy:
            tcp.flush()
            if time.monotonic() > end or self._stop.wait(0.005):
                break

    def _trend_us_per_min(self) -> float | None:
        slope = self._jitter.trend_ns_per_frame()
        if slope is None or self.max_speed or not self.rate_hz:
            return None
        return round(slope * self.rate_hz * self.speed * 60 / 1000, 3)

    # --- results --------------------------------------------------------------------------

    def sent_as(self) -> list[dict]:
        """Per capture, for the BVH formats, the skeleton (segment order and joint tree) and the
        rotation order that go out, and whence: a BVH file's own, the option, or the default
        (None for Calc, which sends the records' segments as they are)."""
        out = []
        for src in self.sources:
            if src.kind == "poses":
                skel, order = src.info.get("skeleton"), src.info.get("rotation_order")
                origin = order_origin = "the BVH file"
            elif FORMATS[self.format].poses:  # computed from the records: our choice
                skel, order = self._skeleton_of(src).name, self.rotation_order
                origin = ("option" if self._skeleton_asked is not None
                          else "the capture" if src.info.get("skeleton") else "format default")
                order_origin = "option" if self._order_asked is not None else "default"
            else:  # Calc: the records' own segment order, no Euler angles
                skel = order = origin = order_origin = None
            out.append({"capture": src.name, "skeleton": skel, "skeleton_origin": origin,
                        "rotation_order": order, "rotation_order_origin": order_origin})
        return out

    def _total_ticks(self) -> int | None:
        """Ticks the replay will send in all; None when it cannot be told (``loop``, ``start``,
        a capture not counted yet)."""
        if self.loop or self.start is not None or not self._lengths:
            return None
        lengths = list(self._lengths)
        if any(n is None for n in lengths):
            total = None
        else:
            left = [max(0, n - (self._skips[k] if k < len(self._skips) else 0))
                    for k, n in enumerate(lengths)]
            if self.frames is not None:
                left = [min(n, self.frames) for n in left]
            total = max(left, default=0)
        if self.duration is not None and not self.max_speed:
            cap = int(np.ceil(self.duration * float(self.rate_hz or DEFAULT_RATE_HZ)
                              * self.speed - 1e-9))
            total = cap if total is None else min(total, cap)
        return total

    def progress(self) -> dict:
        """Where the replay is: ``ticks`` sent (a frame per performer each), ``total`` it will
        send (None: not known), ``position_s`` and ``total_s`` in the capture's time (from its
        start, ``start_time`` included), ``left_s`` of sending at the pace so far, ``loops``."""
        ticks = self._ticks
        total = self._total_ticks()
        rate = float(self.rate_hz or DEFAULT_RATE_HZ)
        offset = self.start_time or 0.0
        pace = rate * self.speed
        if self.max_speed:  # as fast as it goes: the pace so far
            elapsed = (None if self._t_first is None or self._t_last is None
                       else (self._t_last - self._t_first) / 1e9)
            pace = ticks / elapsed if elapsed and ticks > 1 else 0.0
        left = None if total is None or not pace else max(0, total - ticks) / pace
        return {
            "ticks": ticks,
            "total": total,
            "position_s": offset + ticks / rate,
            "total_s": None if total is None else offset + total / rate,
            "left_s": left,
            "loops": self._loops,
        }

    def summary(self) -> dict:
        """Plain JSON-able dict of what was sent and injected.

        ``frames`` is frames played from the captures; ``frames_sent`` those that went out
        intact (played minus dropped, truncated and corrupted: what a receiver can count);
        ``packets_sent`` every write including duplicates and damaged ones. ``expected``: the
        gaps, duplicates, reordered and restarts a receiver that gets every packet counts,
        summed over performers (docs/RECEIVER.md's rule; None for formats without frame
        numbers). With the documented faults it equals the injected counts, restarts including
        one per loop with ``loop_frames="restart"``.
        """
        core = self._core
        elapsed = None
        if self._t_first is not None and self._t_last is not None:
            elapsed = (self._t_last - self._t_first) / 1e9
        ticks = self._ticks
        out: dict = {
            "format": self.format,
            "captures": [s.name for s in self.sources],
            "performers": len(self.sources),
            "rate_hz": self.rate_hz,
            "rate_origin": self.rate_origin,
            "speed": self.speed,
            "max_speed": self.max_speed,
            "frames": 0 if core is None else core.frames_played,
            "frames_sent": 0 if core is None else core.frames_intact(),
            "ticks": ticks,
            "packets_sent": self._packets,
            "bytes_sent": self._bytes,
            "loops": self._loops,
            "faults": (dict.fromkeys(FAULT_KINDS, 0) if core is None
                       else core.fault_counts()),
            "expected": (dict.fromkeys(EXPECTED_KINDS, 0) if core is None else core.expected())
            if FORMATS[self.format].numbered else None,
            "seed": self.faults.seed,
            "duration_s": None if elapsed is None else round(elapsed, 6),
            "send_rate_hz": (round((ticks - 1) / elapsed, 3)
                             if elapsed and ticks > 1 else None),
            "jitter": self._jitter.as_dict(),
            "drift_us": self._jitter.as_dict()["drift_us"],
            "drift_trend_us_per_min": self._trend_us_per_min(),
            "ended": self._ended,
            "error": None if self._error is None else str(self._error),
            "notes": list(self.notes),
            "sent_as": self.sent_as(),
        }
        if self.damaged is not None:
            parts = list(self.damaged.items())  # a reader thread may add more
            lost = [d.messages for _, d in parts if d.what == "chunk"]
            out["damaged"] = {
                "chunks": len(lost),
                "messages_lost": None if None in lost else sum(lost),
                "parts": [{"path": path, **d.as_dict()} for (path, _), d in parts],
            }
        if self._udp is not None:
            host, port = self._udp.target
            out["udp"] = {"target": f"{host}:{port}", "send_errors": self._udp.send_errors}
        if self._tcp is not None:
            out["tcp"] = self._tcp.as_dict()
        return out


__all__ = ["CHUNK_TICKS", "TCP_CLIENT_BUFFER", "ReplayError", "ReplayServer", "StartTimeError"]

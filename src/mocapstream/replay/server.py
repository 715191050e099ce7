"""The replay server: streams captures as Axis Studio would broadcast them, so that everything
runs without a suit.

Three parts, so that reading a file rarely delays a send and no client can stall another:

- a producer thread reads the captures in small batches, numbers the frames (loops, restarts)
  and encodes them into packets, a bounded queue ahead of the schedule (bounded memory, whatever
  the file size). It starts each unit of work right after a send, so that its hold on the GIL
  falls between deadlines rather than on one;
- a sender thread waits for each frame's deadline on an absolute schedule (``pacing``), applies
  the seeded faults and writes each packet to the UDP target and to every TCP client;
- the event loop only accepts TCP clients. Each client has its own bounded buffer of bytes the
  kernel did not take yet; when it is full that client's packets are dropped and counted (only
  whole packets, so its byte stream stays well framed), and a client that stays full for
  ``tcp_stall_s`` is disconnected. The others are unaffected.

Frame numbers on the wire are the capture's own; records without any (a negative ``frame``: a stream
without frame indices recorded before the receiver numbered them) are numbered by their position in
the capture, so a replayed stream is always numbered. With ``loop`` they keep increasing across
loops by default (``loop_frames="continue"``): a receiver sees one unbroken stream, as from a live
suit. ``loop_frames="restart"`` sends each loop with the capture's numbers again, as a playback that
repeats its take would (Axis Studio's Edit-mode Repeat plays the take's frames again); a receiver
then counts one restart per loop. With ``restart_every`` as well, such a loop restarts the counter
at 0 like every other restart, so the numbers never jump forward at a loop.
``summary()["expected"]`` is what a receiver counts under docs/RECEIVER.md's rule.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import queue
import socket
import threading
import time
from collections import deque
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from ..codecs.bvh import _check_order
from ..errors import MocapstreamError
from ..framenumbers import OrderNumbers
from ..skeleton import Skeleton, for_format
from ..skeleton import get as get_skeleton
from .faults import EXPECTED_KINDS, FAULT_KINDS, FaultConfig, FaultInjector, FrameNumbering
from .pacing import JitterStats, Schedule, wait_until
from .packets import BVH_FORMATS, Packetizer, check_format, renumber_poses
from .sources import BATCH_FRAMES, DEFAULT_RATE_HZ, CaptureError, Source, open_sources

#: Ticks (one packet per performer each) per queue item, and queue items held ahead.
CHUNK_TICKS = 16
#: At max speed nothing waits for a deadline: bigger batches amortise numpy's per-call cost.
MAX_SPEED_CHUNK = 256
QUEUE_CHUNKS = 32
#: The producer starts a unit of work this long after a send (the send itself is done by then).
GATE_AFTER_NS = 150_000
#: Longest wait for the packet queue to fill before the first frame (start-up within 1 s).
PREFILL_S = 0.3
#: Bytes a TCP client may have pending in user space before its packets are dropped.
TCP_CLIENT_BUFFER = 4 << 20

#: Formats whose frames carry the frame number (the others: nothing for a receiver to count).
NUMBERED_FORMATS = ("calc", "calc-legacy", "bvh")

#: Per-packet flags from the producer to the sender.
F_FAULTABLE, F_RESTART, F_LOOP = 1, 2, 4

_UNSET: Any = object()


class ReplayError(MocapstreamError):
    """The server cannot start or stream (address in use, host unknown, bad options)."""


class StartTimeError(ReplayError, ValueError):
    """The start time is past the end of a capture: nothing would be sent."""


class _End:
    """Queue marker: the captures are done (``error`` set when a reader failed)."""

    def __init__(self, error: BaseException | None = None) -> None:
        self.error = error


class _TcpClient:
    """One connected client: a non-blocking socket and the bytes it has not taken yet."""

    def __init__(self, sock: socket.socket, address: Any, limit: int) -> None:
        self.sock = sock
        self.address = address
        self.limit = limit
        self.pending: deque[memoryview] = deque()
        self.pending_bytes = 0
        self.packets = 0
        self.dropped = 0
        self.full_since: float | None = None
        self.closed = False
        self.released = False
        self.reading = False
        self.bytes_received = 0
        self.loop: asyncio.AbstractEventLoop | None = None
        self.reason: str | None = None

    def flush(self) -> None:
        while self.pending and not self.closed:
            head = self.pending[0]
            try:
                n = self.sock.send(head)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self.close(f"send failed: {exc.strerror or exc}")
                return
            self.pending_bytes -= n
            if n == len(head):
                self.pending.popleft()
            else:
                self.pending[0] = head[n:]
                return

    def push(self, packet: bytes, now: float, stall_s: float | None) -> None:
        self.flush()
        if self.closed:
            return
        if self.pending_bytes + len(packet) > self.limit:
            self.dropped += 1
            if self.full_since is None:
                self.full_since = now
            elif stall_s is not None and now - self.full_since > stall_s:
                self.close(f"stalled: its buffer stayed full for {stall_s:g} s")
            return
        self.full_since = None
        self.packets += 1
        if self.pending:
            self.pending.append(memoryview(packet))
            self.pending_bytes += len(packet)
            return
        try:
            n = self.sock.send(packet)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as exc:
            self.close(f"send failed: {exc.strerror or exc}")
            return
        if n < len(packet):
            self.pending.append(memoryview(packet)[n:])
            self.pending_bytes += len(packet) - n

    def close(self, reason: str) -> None:
        """Mark closed and shut the connection down (any thread). The descriptor itself is
        closed by ``release`` on the event loop, once the sender thread has let go of it, so
        that no thread ever writes to a descriptor number the OS has reused."""
        if not self.closed:
            self.closed = True
            self.reason = reason
            with contextlib.suppress(OSError):
                self.sock.shutdown(socket.SHUT_RDWR)

    def release(self, loop: asyncio.AbstractEventLoop | None) -> None:
        if self.released:
            return
        self.released = True
        if loop is not None and self.reading:
            with contextlib.suppress(Exception):
                loop.remove_reader(self.sock.fileno())
        self.reading = False
        self.sock.close()

    def drain_input(self) -> None:
        """Read and drop what the client sends (MocapApi sends commands over the same
        connection), so it never blocks on a full buffer; notice a client that left.
        Runs on the event loop (``add_reader``)."""
        while not self.closed:
            try:
                data = self.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self.close(f"receive failed: {exc.strerror or exc}")
                return
            if not data:
                self.close("the client closed the connection")
                return
            self.bytes_received += len(data)
        if self.reading and self.loop is not None:  # closed: stop watching it (EOF stays readable)
            with contextlib.suppress(Exception):
                self.loop.remove_reader(self.sock.fileno())
            self.reading = False

    def as_dict(self) -> dict:
        addr = self.address
        return {
            "address": f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) else str(addr),
            "packets": self.packets,
            "dropped": self.dropped,
            "pending_bytes": self.pending_bytes,
            "bytes_received": self.bytes_received,
            "closed": self.reason,
        }


def _resolve(host: str, port: int, kind: int, *, passive: bool = False) -> tuple:
    try:
        infos = socket.getaddrinfo(host or None, port, type=kind,
                                   flags=socket.AI_PASSIVE if passive else 0)
    except socket.gaierror as exc:
        raise ReplayError(f"cannot resolve host {host!r}: {exc.strerror}") from None
    except (OverflowError, TypeError) as exc:
        raise ReplayError(f"bad address {host!r} port {port!r}: {exc}") from None
    return infos[0]


def _captures(captures: Any) -> list:
    if isinstance(captures, (str, os.PathLike, np.ndarray)):
        return [captures]
    out = list(captures)
    if not out:
        raise ValueError("no capture to replay")
    return out


def _pairs(packets: list[bytes], flags: list[int], nums: list[int]) -> list[list]:
    return [[p, f, n] for p, f, n in zip(packets, flags, nums, strict=True)]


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
    own (``skeleton.for_format``: legacy for bvh-legacy, bvh-string, calc-legacy). A BVH file
    goes out with the skeleton its joint names say and the rotation order its CHANNELS say; a
    ``skeleton`` or ``rotation_order`` that contradicts them is refused (``BvhSettingsError``).
    ``rotation_order``: the Euler order of BVH from records (default YXZ).
    ``summary()["sent_as"]`` says, per capture, which skeleton and rotation order went out.
    ``start_time`` (s) starts each capture at its first frame at or after that time from its
    own first frame: by receive times where the capture has them (``recv_mono_ns``, else
    ``recv_wall_ns``), else by position at the capture's rate. A capture that ends before it
    raises ``StartTimeError`` on opening, before anything is sent. ``progress()`` says where
    the replay is.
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
        #: per source: where ``start_time`` falls (("time", field, ns) or ("pos", index))
        self._start_rules: list[tuple] = []
        #: per source: frames it holds (None: not known, or not yet counted)
        self._lengths: list[int | None] = []
        self._skips: list[int] = []  # per source: frames before the start time
        self.frames = frames
        self.duration = duration
        self.faults = faults or FaultConfig()
        #: as asked (None: a BVH file's own, else the format's: ``skeleton.for_format``)
        self._skeleton_asked = None if skeleton is None else get_skeleton(skeleton)
        self.skeleton = for_format(self.format, skeleton)
        self._order_asked = None if rotation_order is None else _check_order(rotation_order)
        #: the Euler order BVH from records goes out in (BVH files: their own)
        self.rotation_order = self._order_asked or "YXZ"
        self.avatar_names = list(avatar_names or [])
        self.wait_for_clients = int(wait_for_clients)
        self.tcp_client_buffer = int(tcp_client_buffer)
        self.tcp_stall_s = tcp_stall_s
        #: damaged MCAP chunks skipped (``skip_damaged``), by (path, offset); else they raise
        self.damaged: dict | None = {} if skip_damaged else None

        self.sources: list[Source] = []
        self.rate_hz: float | None = None
        self.rate_origin: str | None = None
        self.notes: list[str] = []
        self._udp_sock: socket.socket | None = None
        self._udp_addr: Any = None
        self._listen_sock: socket.socket | None = None
        self._tcp_bound: tuple[str, int] | None = None
        self._accept_task: asyncio.Task | None = None
        self._new_clients: queue.SimpleQueue[_TcpClient] = queue.SimpleQueue()
        self._clients: list[_TcpClient] = []
        self._all_clients: list[_TcpClient] = []
        self._queue: queue.Queue = queue.Queue(maxsize=QUEUE_CHUNKS)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._done: asyncio.Future | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._error: BaseException | None = None

        self._jitter = JitterStats()
        self._numbering = FrameNumbering(self.faults.restart_every)
        self._injector: FaultInjector | None = None
        self._loops = 0
        self._restarts = 0
        self._ticks = 0
        self._frames_played = 0
        self._packets = 0
        self._bytes = 0
        self._send_errors = 0
        self._t_first: int | None = None
        self._t_last: int | None = None
        self._ended = "running"
        self._next_due_ns: int | None = None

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
        self._injector = FaultInjector(self.faults, self._packetizers[0].corrupt)
        if self._listen_sock is not None:
            self._accept_task = asyncio.ensure_future(self._accept())
        for target, name in ((self._produce, "replay-producer"), (self._send, "replay-sender")):
            t = threading.Thread(target=target, name=name, daemon=True)
            self._threads.append(t)
            t.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        self._stop.set()
        if self._accept_task is not None:
            self._accept_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._accept_task
        for t in self._threads:
            await asyncio.to_thread(t.join)
        self._close_all()

    def _close_all(self) -> None:
        for src in self.sources:
            src.close()
        while True:
            try:
                self._all_clients.append(self._new_clients.get_nowait())
            except queue.Empty:
                break
        for c in self._all_clients:
            c.close("server closed")
            c.release(self._loop)
        for s in (self._udp_sock, self._listen_sock):
            if s is not None:
                s.close()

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
        return self._tcp_bound

    @property
    def udp_target(self) -> tuple[str, int] | None:
        return None if self._udp_addr is None else self._udp_addr[:2]

    @property
    def clients(self) -> int:
        return sum(1 for c in self._all_clients if not c.closed) + self._new_clients.qsize()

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
        if "poses" in kinds and self.format not in BVH_FORMATS:
            bvh = next(s.name for s in self.sources if s.kind == "poses")
            raise CaptureError(
                f"{bvh}: a BVH motion file holds joint rotations only: it replays as "
                f"{', '.join(BVH_FORMATS)}, not {self.format}"
            )
        if self.fps is not None:
            self.rate_hz, self.rate_origin = float(self.fps), "option"
        else:
            known = [s for s in self.sources if s.rate_hz]
            if known:
                self.rate_hz, self.rate_origin = known[0].rate_hz, known[0].rate_origin
                others = {round(s.rate_hz, 3) for s in known[1:]} - {round(self.rate_hz, 3)}
                if others:
                    self.notes.append(
                        f"captures have different rates; all go out at {self.rate_hz:g} Hz"
                    )
            else:
                self.rate_hz, self.rate_origin = DEFAULT_RATE_HZ, "default"
                self.notes.append(
                    f"the capture does not say its rate; sending at {DEFAULT_RATE_HZ:g} Hz "
                    "(set one with fps=)"
                )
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
            self._start_rules = [self._seek(src) for src in self.sources]
        self._lengths = [None] * len(self.sources)
        threading.Thread(target=self._count, name="replay-count", daemon=True).start()

    def _count(self) -> None:
        """Frames in each capture, for ``progress()`` (CSV lines are read in full: a thread)."""
        from .sources import count_frames

        for k, src in enumerate(list(self.sources)):
            if self._stop.is_set():
                return
            self._lengths[k] = count_frames(src)

    def _start_rule(self, src: Source, first: Any) -> tuple:
        if src.kind == "records":
            for field in ("recv_mono_ns", "recv_wall_ns"):
                if len(first) and int(first[field].min()) > 0:
                    t0 = int(first[field][0])
                    return ("time", field, t0 + round(self.start_time * 1e9), t0)
        rate = float(src.rate_hz or self.rate_hz or DEFAULT_RATE_HZ)
        return ("pos", int(np.ceil(self.start_time * rate - 1e-6)), rate)

    def _seek(self, src: Source) -> tuple:
        """Pass over ``src``'s frames before ``start_time`` (its first pass resumes at the
        batch holding the start); raise ``StartTimeError`` when it ends before."""
        batches = src.batches()
        rule: tuple = ()
        pos = 0
        last = None
        for batch in batches:
            n = len(batch)
            if not rule:
                if not n:
                    continue
                rule = self._start_rule(src, batch)  # from the capture's first frames
            if rule[0] == "time":
                t = batch[rule[1]]
                hit = bool(n) and bool((t >= rule[2]).any())
                if n:
                    last = (int(t.max()) - rule[3]) / 1e9
            else:
                hit = pos + n > rule[1]
                last = (pos + n - 1) / rule[2]
            if hit:
                src.first, src.rest, src.skipped = batch, batches, pos
                if rule[0] == "time":
                    self._skips.append(pos + int(np.argmax(batch[rule[1]] >= rule[2])))
                else:
                    self._skips.append(rule[1])
                return rule
            pos += n
        ends = "" if last is None else f" (it ends at {last:.3f} s)"
        raise StartTimeError(
            f"start time {self.start_time:g} s is past the end of {src.name}{ends}"
        )

    def _at_start(self, rule: tuple | None, batch: Any, pos: int) -> Any:
        """The part of ``batch`` (first frame at position ``pos``) at or after the start."""
        if rule is None:
            return batch
        if rule[0] == "time":
            return batch[batch[rule[1]] >= rule[2]]
        skip = rule[1] - pos
        return batch[skip:] if skip > 0 else batch

    def _open_sockets(self) -> None:
        if self.udp is not None:
            host, port = self.udp
            family, kind, proto, _, addr = _resolve(host, port, socket.SOCK_DGRAM)
            s = socket.socket(family, kind, proto)
            if family == socket.AF_INET:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            with contextlib.suppress(OSError):
                s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
            self._udp_sock, self._udp_addr = s, addr
        if self.tcp_listen is not None:
            host, port = self.tcp_listen
            family, kind, proto, _, addr = _resolve(host, port, socket.SOCK_STREAM, passive=True)
            s = socket.socket(family, kind, proto)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(addr)
                s.listen(64)
            except OSError as exc:
                s.close()
                raise ReplayError(
                    f"cannot listen on TCP {host}:{port}: {exc.strerror or exc}"
                ) from None
            s.setblocking(False)
            self._listen_sock = s
            self._tcp_bound = tuple(s.getsockname()[:2])

    async def _accept(self) -> None:
        assert self._loop is not None and self._listen_sock is not None
        while True:
            try:
                conn, addr = await self._loop.sock_accept(self._listen_sock)
            except asyncio.CancelledError:
                raise
            except OSError:
                await asyncio.sleep(0.05)  # e.g. out of file descriptors: try again shortly
                continue
            conn.setblocking(False)
            with contextlib.suppress(OSError):
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            client = _TcpClient(conn, addr, self.tcp_client_buffer)
            client.loop = self._loop
            self._loop.add_reader(conn.fileno(), client.drain_input)
            client.reading = True
            self._new_clients.put(client)

    # --- producer thread: captures -> numbered, encoded packets -----------------------------

    def _number(self, k: int, frames: list[int], offset: int, first_protected: bool,
                new_pass: bool) -> tuple[list[int], list[int]]:
        """Wire frame numbers, and each frame's flags: F_FAULTABLE unless faults.PROTECTED,
        F_RESTART where the counter restarts, F_LOOP on a loop's first frame (the sender counts
        these as it sends, so that the summary never counts frames still queued)."""
        num = self._numbering
        nums, flags = [], []
        wrap = new_pass and self.loop_frames == "restart"
        for f in frames:
            nums.append(num.number(k, f + offset, wrap))
            protected = first_protected or num.protect
            flags.append((0 if protected else F_FAULTABLE) | (F_RESTART if num.restarted else 0)
                         | (F_LOOP if new_pass else 0))
            first_protected = new_pass = wrap = False
        return nums, flags

    def _source_packets(self, k: int, src: Source) -> Iterator[list[list]]:
        """Chunks of [packet, flags]; the last frame of each pass is held back one chunk so that
        it can be marked unfaultable (the end of the stream, or a loop restart)."""
        held: list[list] | None = None
        try:
            for chunk, pass_end in self._pass_packets(k, src):
                if pass_end:
                    if held:
                        held[-1][1] &= ~F_FAULTABLE
                    continue
                if held is not None:
                    yield held
                held = chunk
        except Exception:
            if held is not None:  # a bad line further on: what came before it still goes out
                yield held
            raise
        if held is not None:
            yield held

    def _pass_packets(self, k: int, src: Source) -> Iterator[tuple[list[list], bool]]:
        pk = self._packetizers[k]
        chunk = MAX_SPEED_CHUNK if self.max_speed else CHUNK_TICKS
        start = self.start
        limit = self.frames
        emitted = 0
        offset = 0
        if limit == 0:
            return
        fresh = new_pass = False
        rule = self._start_rules[k] if self._start_rules else None
        while True:
            first = last = None
            pose_pos = src.take_skipped()
            pos = pose_pos
            order = OrderNumbers()  # records without frame numbers: numbered by position
            for batch in src.batches():
                if self._stop.is_set():
                    return
                if src.kind == "records":
                    batch = order.fill(batch)
                    n_read = len(batch)
                    batch = self._at_start(rule, batch, pos)
                    pos += n_read
                    if start is not None:
                        batch = batch[batch["frame"] >= start]
                    if not len(batch):
                        continue
                    if first is None:
                        first = int(batch["frame"][0])
                    last = int(batch["frame"][-1])
                    if limit is not None:
                        batch = batch[: limit - emitted]
                    batch = batch.copy()
                    batch["avatar"] = k
                    nums, flags = self._number(k, batch["frame"].tolist(), offset,
                                               emitted == 0 or fresh, new_pass)
                    fresh = new_pass = False
                    batch["frame"] = nums
                    for i in range(0, len(batch), chunk):
                        packets = pk.records(batch[i : i + chunk])
                        yield _pairs(packets, flags[i : i + chunk], nums[i : i + chunk]), False
                else:
                    pos0 = pose_pos
                    pose_pos += len(batch)
                    begin = max(start or 0, rule[1] if rule is not None else 0)
                    keep = [(p, pos0 + j) for j, p in enumerate(batch) if pos0 + j >= begin]
                    if not keep:
                        continue
                    if first is None:
                        first = keep[0][1]
                    last = keep[-1][1]
                    if limit is not None:
                        keep = keep[: limit - emitted]
                    nums, flags = self._number(k, [pos for _, pos in keep], offset,
                                               emitted == 0 or fresh, new_pass)
                    fresh = new_pass = False
                    batch = renumber_poses([p for p, _ in keep], k, nums)
                    for i in range(0, len(batch), chunk):
                        packets = pk.poses(batch[i : i + chunk])
                        yield _pairs(packets, flags[i : i + chunk], nums[i : i + chunk]), False
                emitted += len(batch)
                if limit is not None and emitted >= limit:
                    yield [], True
                    return
            yield [], True
            if first is None or not self.loop:
                return
            fresh = self.loop_frames == "restart"  # the new pass's first frame restarts
            new_pass = True
            if self.loop_frames == "continue":
                offset += last - first + 1

    def _produce(self) -> None:
        gens = [self._source_packets(k, s) for k, s in enumerate(self.sources)]
        pending: list[deque[list]] = [deque() for _ in gens]
        live = list(range(len(gens)))
        error: BaseException | None = None
        try:
            while live and not self._stop.is_set():
                for k in list(live):
                    if not pending[k]:
                        self._gate()
                        try:
                            pending[k].extend(next(gens[k]))
                        except StopIteration:
                            live.remove(k)
                n = min((len(pending[k]) for k in live), default=0)
                if n == 0:
                    continue
                chunk = [[(k, *pending[k].popleft()) for k in live] for _ in range(n)]
                if not self._put(chunk):
                    return
            # performers whose captures are longer than the others' go on alone
        except BaseException as exc:  # a reader's error further on: stop with its message
            error = exc
        self._put(_End(error))

    def _gate(self) -> None:
        """Start each unit of producer work (a read and an encode: up to a few ms of the GIL)
        just after a send, unless the queue runs low. Reading or encoding while a deadline falls
        would delay that send by as long (the sender needs the GIL); right after a send the
        work has a whole frame period to itself."""
        due = self._next_due_ns
        if due is None or self._queue.qsize() < QUEUE_CHUNKS // 4:
            return
        if due > time.perf_counter_ns():
            wait_until(due + GATE_AFTER_NS, self._stop)

    def _put(self, item: Any) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    # --- sender thread: schedule, faults, sockets -------------------------------------------

    def _emit(self, packet: bytes) -> None:
        self._packets += 1
        self._bytes += len(packet)
        if self._udp_sock is not None:
            try:
                self._udp_sock.sendto(packet, self._udp_addr)
            except OSError:
                self._send_errors += 1
        if self._clients:
            now = time.monotonic()
            for c in self._clients:
                c.push(packet, now, self.tcp_stall_s)

    def _take_clients(self) -> None:
        while True:
            try:
                c = self._new_clients.get_nowait()
            except queue.Empty:
                break
            self._clients.append(c)
            self._all_clients.append(c)
        if any(c.closed for c in self._clients):
            for c in self._clients:
                if c.closed:
                    self._release_later(c)
            self._clients = [c for c in self._clients if not c.closed]

    def _release_later(self, c: _TcpClient) -> None:
        if self._loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop is closed: _close_all does it
                self._loop.call_soon_threadsafe(c.release, self._loop)

    def _wait_for_clients(self) -> bool:
        while len(self._clients) < self.wait_for_clients:
            if self._stop.wait(0.01):
                return False
            self._take_clients()
        return True

    def _wait_prefill(self) -> bool:
        """Let the producer fill its queue (at most ``PREFILL_S``) before the clock starts, so
        that its start-up burst does not compete with the first sends."""
        end = time.monotonic() + PREFILL_S
        while not self._queue.full() and self._producer_alive() and time.monotonic() < end:
            if self._stop.wait(0.005):
                return False
        return True

    def _producer_alive(self) -> bool:
        return bool(self._threads) and self._threads[0].is_alive()

    def _send(self) -> None:
        injector = self._injector
        assert injector is not None
        schedule: Schedule | None = None
        i = 0
        rate = float(self.rate_hz or DEFAULT_RATE_HZ)
        try:
            while not self._stop.is_set():
                try:
                    item = self._queue.get(timeout=0.1)
                except queue.Empty:
                    continue
                if isinstance(item, _End):
                    self._error = item.error
                    self._ended = "error" if item.error else "end of capture"
                    break
                stopped = False
                for tick in item:
                    self._take_clients()
                    if schedule is None:
                        if not self._wait_for_clients() or not self._wait_prefill():
                            stopped = True
                            break
                        schedule = Schedule(rate, self.speed)
                        self._t_first = schedule.t0_ns
                    if self.duration is not None:
                        if self.max_speed:
                            over = time.perf_counter_ns() - schedule.t0_ns >= self.duration * 1e9
                        else:
                            over = schedule.offset_s(i) >= self.duration
                        if over:
                            self._ended = "duration"
                            stopped = True
                            break
                    if not self.max_speed:
                        due = schedule.deadline_ns(i)
                        self._next_due_ns = due
                        now = wait_until(due, self._stop)
                        if self._stop.is_set():
                            stopped = True
                            break
                        self._jitter.add(now - due)
                    for avatar, packet, flags, number in tick:
                        if flags & F_RESTART:
                            self._restarts += 1
                        if flags & F_LOOP and avatar == 0:
                            self._loops += 1
                        for out in injector.apply(avatar, packet, bool(flags & F_FAULTABLE),
                                                  number):
                            self._emit(out)
                        self._frames_played += 1
                    self._t_last = time.perf_counter_ns()
                    i += 1
                    self._ticks = i
                if stopped:
                    break
            for out in injector.flush():
                self._emit(out)
            self._drain_clients()
        except BaseException as exc:  # never die silently: wait_done() raises it
            self._error = exc
            self._ended = "error"
        finally:
            if self._stop.is_set() and self._ended == "running":
                self._ended = "stopped"
            if self._loop is not None and self._done is not None:
                with contextlib.suppress(RuntimeError):
                    self._loop.call_soon_threadsafe(self._set_done)

    def _set_done(self) -> None:
        if self._done is not None and not self._done.done():
            self._done.set_result(None)

    def _drain_clients(self, timeout: float = 1.0) -> None:
        """Give clients that lag a moment to take what is pending (bounded: never hangs)."""
        end = time.monotonic() + timeout
        while any(c.pending and not c.closed for c in self._clients):
            for c in self._clients:
                c.flush()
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
            elif self.format in BVH_FORMATS:  # computed from the records: our choice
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
        counts = dict.fromkeys(FAULT_KINDS, 0)
        if self._injector is not None:
            counts.update(self._injector.counts)
        counts["restarts"] = self._restarts
        damaged = counts["dropped"] + counts["truncated"] + counts["corrupted"]
        elapsed = None
        if self._t_first is not None and self._t_last is not None:
            elapsed = (self._t_last - self._t_first) / 1e9
        out: dict = {
            "format": self.format,
            "captures": [s.name for s in self.sources],
            "performers": len(self.sources),
            "rate_hz": self.rate_hz,
            "rate_origin": self.rate_origin,
            "speed": self.speed,
            "max_speed": self.max_speed,
            "frames": self._frames_played,
            "frames_sent": self._frames_played - damaged,
            "ticks": self._ticks,
            "packets_sent": self._packets,
            "bytes_sent": self._bytes,
            "loops": self._loops,
            "faults": counts,
            "expected": (self._injector.expected() if self._injector is not None
                         else dict.fromkeys(EXPECTED_KINDS, 0))
            if self.format in NUMBERED_FORMATS else None,
            "seed": self.faults.seed,
            "duration_s": None if elapsed is None else round(elapsed, 6),
            "send_rate_hz": (round((self._ticks - 1) / elapsed, 3)
                             if elapsed and self._ticks > 1 else None),
            "jitter": self._jitter.as_dict(),
            "drift_us": self._jitter.as_dict()["drift_us"],
            "drift_trend_us_per_min": self._trend_us_per_min(),
            "ended": self._ended,
            "error": None if self._error is None else str(self._error),
            "notes": list(self.notes),
            "sent_as": self.sent_as(),
        }
        if self.damaged is not None:
            parts = list(self.damaged.items())  # the producer thread may add more
            lost = [d.messages for _, d in parts if d.what == "chunk"]
            out["damaged"] = {
                "chunks": len(lost),
                "messages_lost": None if None in lost else sum(lost),
                "parts": [{"path": path, **d.as_dict()} for (path, _), d in parts],
            }
        if self._udp_sock is not None:
            host, port = self._udp_addr[:2]
            out["udp"] = {"target": f"{host}:{port}", "send_errors": self._send_errors}
        if self._listen_sock is not None:
            host, port = self.tcp_address or ("?", 0)
            out["tcp"] = {
                "listen": f"{host}:{port}",
                "clients_total": len(self._all_clients),
                "clients_now": self.clients,
                "clients": [c.as_dict() for c in self._all_clients],
            }
        return out


__all__ = ["CHUNK_TICKS", "TCP_CLIENT_BUFFER", "ReplayError", "ReplayServer", "StartTimeError"]

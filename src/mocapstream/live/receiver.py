"""The live receiver: transports in, one ring per avatar, subscriptions and callbacks out.

One receive path (docs/RECEIVER.md, "The one path"): a transport owns its socket loop, stamps
each datagram as it reads it and hands it to ``Receiver.feed``; ``end_batch`` closes each
wake-up. Full-body PNS Calc frames are staged where they were received and decoded together by
``calc_batch.decode_rows`` (a batch of one included); every other packet decodes through the
format's codec. Either way, runs of one avatar's decoded records reach their ``Stream`` through
``Stream.append``, which alone writes the ring and accounts frame numbers. Everything else
(Lost tallies, callbacks, waking readers, ``wait_for_frames``) runs once per receive batch.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import struct
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from ..codecs import calc_batch
from ..codecs.calc import unknown_mask_bits
from ..codecs.calc_batch import CalcBatch, decode_rows, is_full_pns
from ..codecs.errors import DecodeError
from ..codecs.registry import skeleton_for
from ..errors import MocapstreamError
from ..framenumbers import REORDER_WINDOW, RESTART_JUMP
from ..record import FRAME_DTYPE
from ..skeleton import Skeleton
from .source_filter import SourceFilter
from .stats import MalformedCounter, NoteCounter
from .stream import Stream
from .subscription import Subscription
from .udp import DEFAULT_PORT, DEFAULT_RCVBUF, RECV_BUFFER, UdpTransport

log = logging.getLogger("mocapstream.live")

FrameCallback = Callable[[np.ndarray], Any]

_DEFAULT_UDP = ("0.0.0.0", DEFAULT_PORT)
#: Streams a receiver makes for avatar indices it sees (``max_avatars``). A stage has a handful
#: of performers, while the avatar index is a u32 any sender may set: each stream's ring is
#: about 20 MB once full at the default capacity, so 16 streams cap that at about 320 MB.
DEFAULT_MAX_AVATARS = 16
_UNSET: Any = object()

_PEEK = calc_batch.PEEK.unpack_from
_FULL_BYTES = calc_batch.FRAME_BYTES
#: Batches of at least this many frames of one known performer decode in place (below, the
#: views of the reserved slots cost more than the copy they save)
_IN_PLACE = 8
#: FRAME_DTYPE's first fields: frame i8 @0, recv_mono_ns i8 @8, recv_wall_ns i8 @16, avatar u4 @24
_FIXED = struct.Struct("<qqqI")
assert [FRAME_DTYPE.fields[n][1] for n in ("frame", "recv_mono_ns", "recv_wall_ns", "avatar")] == [
    0, 8, 16, 24
]


def _name(raw: Any) -> str:
    return bytes(raw).split(b"\0", 1)[0].decode("utf-8", errors="replace")


class _Format:
    """How one wire format decodes, looked up in the codec registry (``codecs.FORMATS``): its
    record dtype, whether the batched Calc path applies, and the generic decode."""

    def __init__(
        self,
        name: str,
        skeleton: Skeleton,
        rotation_order: str,
        allow_nonfinite: bool,
    ) -> None:
        from .. import codecs

        codec = codecs.FORMATS.get(name)
        if codec is None:
            raise ValueError(
                f"unknown format {name!r}; choose one of {', '.join(codecs.FORMATS)}"
            )
        self.name = name
        self.codec = codec
        self.module = codec.module
        self.fast = codec.batched
        self.skeleton = skeleton
        self.rotation_order = rotation_order
        self.allow_nonfinite = allow_nonfinite
        self.dtype = codec.dtype
        self._options = {"skeleton": skeleton, "rotation_order": rotation_order,
                         "allow_nonfinite": allow_nonfinite}

    def decode(self, data: Any) -> tuple[np.ndarray, dict[int, str]]:
        """Generic path: every frame in ``data`` as ``self.dtype`` records (recv times 0), and
        the avatar names the frames carry."""
        return self.codec.decode_named(data, **self._options)

    def framer(self) -> Any:
        from ..codecs import Framer

        return Framer(self.name)


class Receiver:
    """Receive one or more performers' frames over UDP and/or TCP.

    ``async with Receiver(udp=("0.0.0.0", 7012)) as rx:`` binds (or connects) on entry and stops
    on exit. With neither ``udp`` nor ``tcp`` given it listens on UDP 0.0.0.0:7012 (the port Axis
    Studio's broadcast uses in Noitom's demos).

    Options: ``capacity`` frames per avatar ring (default 4096, 17 s at 240 Hz); ``spill`` frames
    each ``block`` subscriber may keep beyond the ring (default = capacity); ``rcvbuf`` bytes asked
    for SO_RCVBUF (granted size in stats); ``sources`` accept UDP datagrams only from these
    senders (addresses, networks such as ``10.0.0.0/24``, or host names resolved here; see
    ``source_filter``);
    ``multicast_interface`` for joining a group; ``allow_nonfinite`` keeps frames with NaN / inf
    (default: dropped and counted as malformed ``non-finite``); ``skeleton`` the sender's segment
    order, None (default) for the format's own (``codecs.registry.skeleton_for``: legacy for Axis
    Neuron's bvh-legacy, bvh-string and calc-legacy); ``idle_timeout``, ``backoff_initial``,
    ``backoff_max``, ``on_state`` for TCP; ``reorder_window`` and ``restart_jump`` for frame-number
    accounting (see ``framenumbers.FrameNumbers``); ``preallocate`` avatar indices whose streams
    exist from the start (default: avatar 0); other avatars get theirs on their first frame, while
    fewer than ``max_avatars`` streams exist (default ``DEFAULT_MAX_AVATARS`` = 16, the preallocated
    and asked-for ones included): frames of further avatars are counted as malformed
    ``avatar-limit`` and nothing is allocated for them. A new stream costs about 0.4 ms on the loop:
    its ring's pages are faulted in a little ahead of the writes as it fills (see ``ring``), not all
    at once. ``close()`` closes the readers and drops every reference back to the receiver, so its
    rings are freed once it is dropped.
    """

    def __init__(
        self,
        udp: tuple[str, int] | None = _UNSET,
        tcp: tuple[str, int] | None = None,
        format: str = "calc",
        skeleton: Skeleton | str | None = None,
        capacity: int = 4096,
        *,
        spill: int | None = None,
        rcvbuf: int | None = DEFAULT_RCVBUF,
        sources: SourceFilter | Iterable[str] | None = None,
        multicast_interface: str | int | None = None,
        reuse_port: bool = False,
        rotation_order: str = "YXZ",
        allow_nonfinite: bool = False,
        idle_timeout: float | None = 5.0,
        backoff_initial: float = 0.1,
        backoff_max: float = 5.0,
        on_state: Callable[[str, str], Any] | None = None,
        reorder_window: int = REORDER_WINDOW,
        restart_jump: int = RESTART_JUMP,
        max_batch: int = 256,
        preallocate: Iterable[int] = (0,),
        max_avatars: int = DEFAULT_MAX_AVATARS,
    ) -> None:
        if udp is _UNSET:
            udp = _DEFAULT_UDP if tcp is None else None
        if capacity < 2:
            raise ValueError(f"capacity must be at least 2 frames, got {capacity}")
        if max_avatars < 1:
            raise ValueError(f"max_avatars must be at least 1, got {max_avatars}")
        self.max_avatars = int(max_avatars)
        self.skeleton = skeleton_for(format, skeleton)  # None: the format's own (legacy for
        # Axis Neuron's bvh-legacy, bvh-string, calc-legacy; Axis Studio otherwise)
        self._fmt = _Format(format, self.skeleton, rotation_order, allow_nonfinite)
        self.format = format
        self.dtype: np.dtype = self._fmt.dtype
        self._poses = self._fmt.codec.poses  # a BVH format: poses, not records
        self.capacity = int(capacity)
        self.spill = int(capacity if spill is None else spill)
        self._stream_opts = {"reorder_window": reorder_window, "restart_jump": restart_jump}
        self._streams: dict[int, Stream] = {}
        self._preallocate = tuple(dict.fromkeys(int(a) for a in preallocate))
        if len(self._preallocate) > self.max_avatars:
            raise ValueError(
                f"{len(self._preallocate)} avatars to preallocate but max_avatars is "
                f"{self.max_avatars}: raise max_avatars (--max-avatars)"
            )
        self._any_subs: set[Subscription] = set()  # avatar=None subscriptions
        self._subs: list[Subscription] = []
        self._callbacks: list[tuple[FrameCallback, int | None]] = []
        self._callback_errors = 0
        self._frame_waiters: list[tuple[int, int | None, asyncio.Future]] = []
        self.malformed = MalformedCounter()
        #: said once per kind: field-mask bits we do not know, NaN positions, bone offsets
        self.notes = NoteCounter()
        self._checked: set[int] = set()  # BVH streams whose first frame was checked
        #: formats the first packet refused for its start token looks like (None: none yet)
        self.looks_like: list[str] | None = None
        self.frames = 0
        self.internal_errors = 0
        self._started_mono = 0
        self._started_wall = 0
        self._running = False
        self._closed = False
        self._udp: UdpTransport | None = None
        self._tcp: Any = None
        self._control: Any = None  # RemoteControl, over TCP
        self._udp_args = udp
        self._tcp_args = tcp
        if sources is not None and udp is None:
            raise ValueError("sources (allow-from) filters UDP senders, and this receiver has "
                             "no UDP socket")
        self._udp_opts = {
            "rcvbuf": rcvbuf,
            # parsed (and names resolved) here: a bad entry is a ValueError before any socket
            "sources": SourceFilter.of(sources),
            "multicast_interface": multicast_interface,
            "reuse_port": reuse_port,
            "max_batch": max_batch,
        }
        self._tcp_opts = {
            "idle_timeout": idle_timeout,
            "backoff_initial": backoff_initial,
            "backoff_max": backoff_max,
            "on_state": on_state,
        }
        self._allow_nonfinite = allow_nonfinite
        self._itemsize = self.dtype.itemsize
        self._batch: CalcBatch | None = None
        if self._fmt.fast:
            # 64 staged frames (330 KiB) stay in cache; 256 measured 2-3x slower per frame
            self._batch = CalcBatch(min(64, max_batch, max(1, self.capacity // 2)))
            self._rows = self._batch.rows
            # the batch decodes into these records, whose runs are copied into the rings
            self._scratch = np.zeros(self._batch.max_frames, FRAME_DTYPE)
            f0 = calc_batch.FLOAT0
            words = self._scratch.view(np.uint32).reshape(self._batch.max_frames, -1)
            self._scratch_floats = words[:, f0 : f0 + calc_batch.N_FLOAT]
            self._scratch_bytes = memoryview(self._scratch.view(np.uint8).reshape(-1))
            # the same records as opaque bytes: a ring copies them with one memcpy
            void = self._scratch.view(np.dtype((np.void, FRAME_DTYPE.itemsize)))
            # the views a batch of k frames decodes through, made once for every k (slicing
            # four arrays per batch was a measurable share of a 1-frame batch)
            floats = self._scratch_floats
            lost = self._scratch["lost"]
            payload = self._batch.words[:, calc_batch.HEADER // 4 : calc_batch.FRAME_WORDS]
            self._views = [
                (payload[:k], floats[:k], lost[:k], void[:k])
                for k in range(self._batch.max_frames + 1)
            ]
        else:
            self._rows = [memoryview(bytearray(RECV_BUFFER))]

    # -- lifecycle ----------------------------------------------------------------------------
    async def start(self) -> Receiver:
        if self._running:
            return self
        loop = asyncio.get_running_loop()
        for avatar in self._preallocate:
            if avatar not in self._streams:
                self._new_stream(avatar).announced = False
        self._started_mono, self._started_wall = time.monotonic_ns(), time.time_ns()
        if self._udp_args is not None:
            host, port = self._udp_args
            self._udp = UdpTransport(host, port, self, **self._udp_opts)
            self._udp.open(loop)
            self.malformed.where = f"udp {host}:{self._udp.bound_address[1]}"
        if self._tcp_args is not None:
            from .control import RemoteControl
            from .tcp import TcpClient

            host, port = self._tcp_args
            control = self._control = RemoteControl(self._send_command)
            user_on_state = self._tcp_opts.get("on_state")

            def on_state(state: str, reason: str) -> Any:
                if state != "connected":  # what was sent on that connection gets no reply
                    control.connection_lost(f"the connection to {host}:{port} is {state}"
                                            f"{f' ({reason})' if reason else ''}")
                return None if user_on_state is None else user_on_state(state, reason)

            self._tcp = TcpClient(
                host,
                port,
                self._fmt.framer,
                self,
                self.malformed.add,
                on_command=control.received,
                **{**self._tcp_opts, "on_state": on_state},
            )
            self._tcp.start()
            if self._udp is None:
                self.malformed.where = f"tcp {host}:{port}"
        self._running = True
        return self

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._running = False
        if self._udp is not None:
            self._udp.close()
        if self._tcp is not None:
            await self._tcp.close()
        if self._control is not None:
            self._control.close("receiver closed")
        # Readers are closed (they may still read what they hold) and every reference back to
        # this receiver is dropped (transport callbacks, streams' cursors, callbacks): without
        # these cycles the rings are freed as soon as the program drops the receiver, not at
        # some later garbage collection.
        for sub in list(self._subs):
            sub.close()
        self._callbacks.clear()
        for n, _, fut in self._frame_waiters:
            if not fut.done():
                fut.set_exception(
                    MocapstreamError(f"receiver closed before {n} frames arrived ({self.frames})")
                )
        self._frame_waiters.clear()

    async def __aenter__(self) -> Receiver:
        try:
            return await self.start()
        except BaseException:
            await self.close()
            raise

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def bound_address(self) -> tuple[str, int] | None:
        """The UDP address actually bound (the real port when 0 was asked), else None."""
        return None if self._udp is None else self._udp.bound_address

    @property
    def tcp(self) -> Any:
        """The TCP client (its ``state``, ``wait_state(state, timeout)``), or None."""
        return self._tcp

    # -- remote commands (docs/PROTOCOL.md, "Remote commands") -------------------------------
    def _send_command(self, frame: bytes) -> None:
        self._tcp.send(frame)

    def _remote(self) -> Any:
        from ..codecs.registry import FORMATS

        if self._control is None or FORMATS[self.format].text:
            from .control import NoCommandChannel

            if self._control is not None:  # its stream is cut as text: a reply never comes up
                raise NoCommandChannel(
                    f"a {self.format} receiver reads its TCP stream as text and cannot take "
                    "command replies (sending one would also corrupt the next frame): use a "
                    "binary format's receiver for commands"
                )
            raise NoCommandChannel(
                "remote commands travel over TCP only (MocapApi sends none over UDP): "
                "make the receiver with tcp=(host, port)"
            )
        return self._control

    async def command(self, name: str, *, timeout: float | None = 5.0, check: bool = True,
                      **fields: Any) -> Any:
        """Send remote command ``name`` (``fields`` are its JSON fields, e.g. ``TakeName``) and
        return its Result (``code``, ``message``, ``ok``). Waits up to ``timeout`` s for the
        connection, then as long again for the Result. Raises ``CommandTimeout``,
        ``CommandFailed`` (a failure code, when ``check``), ``NoCommandChannel`` over UDP."""
        control = self._remote()
        from .control import CommandTimeout

        if self._tcp.state != "connected":
            try:
                await self._tcp.wait_state("connected", timeout)
            except asyncio.TimeoutError:
                raise CommandTimeout(
                    f"{name}: not connected to {self._tcp.host}:{self._tcp.port} "
                    f"in {timeout:g} s ({self._tcp.reason})") from None
        return await control.command(name, timeout=timeout, check=check, **fields)

    async def start_capture(self, device_radio: Any = None, **kw: Any) -> Any:
        """StartCapture (``DeviceRadio`` when given)."""
        fields = {} if device_radio is None else {"DeviceRadio": device_radio}
        return await self.command("StartCapture", **fields, **kw)

    async def stop_capture(self, extra: str = "Hibernate", **kw: Any) -> Any:
        """StopCapture with ``ExtraFlag`` ``Hibernate`` or ``PowerOff``."""
        if extra not in ("Hibernate", "PowerOff"):
            raise ValueError(f"extra must be 'Hibernate' or 'PowerOff', got {extra!r}")
        return await self.command("StopCapture", ExtraFlag=extra, **kw)

    async def start_recording(self, take: str, **kw: Any) -> Any:
        """StartRecored (MocapApi's spelling) of take ``take``."""
        return await self.command("StartRecored", TakeName=take, **kw)

    async def stop_recording(self, **kw: Any) -> Any:
        """StopRecored (MocapApi's spelling)."""
        return await self.command("StopRecored", **kw)

    async def zero_position(self, avatar: str, **kw: Any) -> Any:
        return await self.command("ZeroPosition", AvatarName=avatar, **kw)

    async def calibrate(self, avatar: str, device_radio: Any = None, **kw: Any) -> Any:
        """CalibrateMotion of ``avatar`` (progress messages are not known: only the Result)."""
        fields: dict[str, Any] = {"AvatarName": avatar}
        if device_radio is not None:
            fields["DeviceRadio"] = device_radio
        return await self.command("CalibrateMotion", **fields, **kw)

    async def resume_original_posture(self, avatar: str, **kw: Any) -> Any:
        return await self.command("ResumeOriginalPosture", AvatarName=avatar, **kw)

    async def wait_notification(self, event: str | None = None, *,
                                timeout: float | None = 5.0, after: int = 0) -> Any:
        """The first kept notification (``Notify``: ``event``, ``body``) of ``event``, waiting
        up to ``timeout`` s; ``after`` skips that many kept ones."""
        return await self._remote().wait_notification(event, timeout=timeout, after=after)

    def notifications(self) -> Any:
        """``async for note in rx.notifications():`` every notification from now on."""
        return self._remote().notifications()

    @property
    def received_notifications(self) -> list:
        """The notifications kept so far (the last ``control.NOTIFY_BACKLOG``)."""
        return [] if self._control is None else list(self._control.notes)

    @property
    def avatars(self) -> list[int]:
        return sorted(a for a, s in self._streams.items() if s.announced or s.frames)

    def stream(self, avatar: int) -> Stream:
        stream = self._streams.get(avatar) or self._new_stream(avatar)
        stream.announced = True
        return stream

    # -- the one receive path -----------------------------------------------------------------
    # A transport receives each datagram into ``receive_rows[row]`` (TCP: its Framer's frames,
    # wherever they are), stamps it and calls ``feed``; after each wake-up it calls
    # ``end_batch``. Full-body PNS Calc frames (nearly every live frame) are only staged by
    # ``feed``; every other packet decodes at once through ``_Format`` (after the staged ones,
    # so each stream keeps arrival order). Both decodes end in ``_deliver``: runs of one
    # avatar's records go to ``Stream.append``, the only writer of a stream's ring and counts.
    @property
    def receive_rows(self) -> list[memoryview]:
        """The buffers a transport receives datagrams into: ``feed`` returns the index of the
        one the next datagram goes into (a staged Calc frame is decoded where it was read)."""
        return self._rows

    def feed(self, data: Any, nbytes: int, recv_mono_ns: int, recv_wall_ns: int) -> int:
        """One datagram (or one framed TCP frame): ``data[:nbytes]``, stamped when it was read.

        The transports' public way in (also for tools that feed packets without a socket).
        Never raises: a bad packet is counted as malformed by kind (logged once per kind), a
        bug as an internal error. Returns the receive row for the next datagram.
        """
        batch = self._batch
        try:
            if batch is not None:
                if nbytes == _FULL_BYTES:
                    h = _PEEK(data, 0)
                    if data is batch.rows[batch.k]:  # received into its staging row (UDP)
                        staged = batch.stage_received(h, recv_mono_ns, recv_wall_ns)
                    elif is_full_pns(h, nbytes):  # TCP: copied into its row
                        batch.add(data, h[3], h[4], recv_mono_ns, recv_wall_ns)
                        staged = True
                    else:
                        staged = False
                    if staged:
                        if batch.k == batch.max_frames:
                            self._decode_staged()
                        return batch.k
                if batch.k:
                    self._decode_staged()
            self._decode_other(bytes(data[:nbytes]), recv_mono_ns, recv_wall_ns)
        except Exception as exc:  # a bug must not stop the receiver; count and log it once
            self._internal_error(exc)
            if batch is not None:
                batch.clear()
        return 0 if batch is None else batch.k

    def end_batch(self) -> None:
        """A transport's wake-up is over: decode what is staged, flush every stream that got
        frames (Lost tallies, callbacks, waking readers and ``wait_for_frames``)."""
        try:
            if self._batch is not None and self._batch.k:
                self._decode_staged()
            for stream in self._streams.values():
                if stream.batch_start != stream.ring.end:
                    self._flush(stream)
        except Exception as exc:
            self._internal_error(exc)

    def _new_stream(self, avatar: int) -> Stream:
        scratch = self._batch.max_frames if self._batch is not None else 1
        stream = Stream(avatar, self.dtype, self.capacity, scratch=scratch, **self._stream_opts)
        self._streams[avatar] = stream
        for sub in self._any_subs:
            sub.attach(stream)
        return stream

    def _stream_for(self, avatar: int, name: str, count: int) -> Stream | None:
        """The stream of ``count`` decoded frames of ``avatar``; None (counted as malformed
        ``avatar-limit``) for a new avatar while ``max_avatars`` streams exist: a flood of
        avatar indices must not allocate a ring for each, and a stream exists only once one of
        its frames decoded (a garbage datagram allocates nothing)."""
        stream = self._streams.get(avatar)
        if stream is not None:
            return stream
        if len(self._streams) >= self.max_avatars:
            self.malformed.add(
                "avatar-limit",
                f"a frame of avatar {avatar} while {len(self._streams)} avatar streams exist "
                f"(max_avatars={self.max_avatars}); its frames are not kept",
                count,
            )
            return None
        stream = self._new_stream(avatar)
        stream.rename(name)
        return stream

    def _decode_staged(self) -> None:
        """The Calc decode: every staged frame at once (``calc_batch.decode_rows``, also for a
        batch of one), into the scratch records, then runs of one avatar into their streams in
        arrival order (a large batch of one known performer: into its reserved ring slots, see
        ``_in_place``). A frame that fails the vectorised checks goes through the codec, which
        says exactly why (``_decode_other``)."""
        batch = self._batch
        k = batch.k
        try:
            payload, floats, lost, out = self._views[k]
            avatars, numbers, mono, wall = batch.avatars, batch.frames, batch.mono, batch.wall
            pack, item = _FIXED.pack_into, self._itemsize
            if k >= _IN_PLACE and self._in_place(k):  # one known performer, a large batch
                return
            bad = decode_rows(payload, floats, lost, allow_nonfinite=self._allow_nonfinite)
            raw = self._scratch_bytes
            for j in range(k):  # frame, recv_mono_ns, recv_wall_ns, avatar: one C call each
                pack(raw, j * item, numbers[j], mono[j], wall[j], avatars[j])
            rows = batch.rows
            if bad is None and avatars.count(avatars[0]) == k:  # one performer: one run
                self._deliver_calc(avatars[0], out, numbers, rows[k - 1])
                return
            flags = [False] * k if bad is None else bad.tolist()
            j = 0
            while j < k:
                if flags[j]:
                    self._decode_other(batch.frame_bytes(j), mono[j], wall[j])
                    j += 1
                    continue
                a, e = avatars[j], j + 1
                while e < k and avatars[e] == a and not flags[e]:
                    e += 1
                self._deliver_calc(a, out[j:e], numbers[j:e], rows[e - 1])
                j = e
        finally:
            batch.clear()

    def _in_place(self, k: int) -> bool:
        """A batch of one known performer decodes straight into its stream's reserved scratch
        slots (no copy of 4808-byte records through the scratch records: at flood rates that
        copy cost about a tenth of the throughput). False, with nothing committed, when the
        batch has several performers, a new one, slots that wrap, or a frame the vectorised
        checks refuse (then the general path decodes it again and lets the codec say why)."""
        batch = self._batch
        avatars = batch.avatars
        first = avatars[0]
        stream = self._streams.get(first)
        if stream is None or avatars.count(first) != k:
            return False
        slots = stream.reserve(k)
        if slots is None:
            return False
        words = slots.view(np.uint32).reshape(k, -1)
        f0 = calc_batch.FLOAT0
        bad = decode_rows(
            self._views[k][0],
            words[:, f0 : f0 + calc_batch.N_FLOAT],
            slots.view(FRAME_DTYPE)["lost"],
            allow_nonfinite=self._allow_nonfinite,
        )
        if bad is not None:
            return False
        raw = memoryview(slots.view(np.uint8))
        pack, item = _FIXED.pack_into, self._itemsize
        numbers, mono, wall = batch.frames, batch.mono, batch.wall
        for j in range(k):
            pack(raw, j * item, numbers[j], mono[j], wall[j], first)
        self._deliver_calc(first, slots, numbers, batch.rows[k - 1])
        return True

    def _deliver_calc(self, avatar: int, records: np.ndarray, numbers: list[int], last: Any
                      ) -> None:
        """A run of staged frames of one avatar; ``last`` the run's last datagram (its name)."""
        name = last[14:46]
        stream = self._streams.get(avatar) or self._stream_for(avatar, "", len(records))
        if stream is None:
            return
        if name != stream.name_raw:  # the wire's name changed (or the stream is new)
            raw = bytes(name)
            stream.rename(_name(raw), raw)
        if stream.append(records, numbers):
            self._flush(stream)

    def _decode_other(self, data: bytes, recv_mono_ns: int, recv_wall_ns: int) -> None:
        """The decode of every other packet: the format's codec (``_Format.decode``)."""
        try:
            frames, names = self._fmt.decode(data)
        except DecodeError as exc:
            self._malformed(exc, data)
            return
        if not len(frames):
            return
        frames["recv_mono_ns"] = recv_mono_ns
        frames["recv_wall_ns"] = recv_wall_ns
        if self._batch is not None and (unknown := unknown_mask_bits(data)):
            self._note_mask_bits(unknown, data)  # decoded: a note, not a malformed frame
        avatars = frames["avatar"].tolist()
        k, j = len(avatars), 0
        while j < k:
            a, e = avatars[j], j + 1
            while e < k and avatars[e] == a:
                e += 1
            name = names.get(a) if names else None
            stream = self._stream_for(a, name or "", e - j)
            if stream is not None:
                if name is not None and name != stream.name:
                    stream.rename(name)
                if self._poses and a not in self._checked:
                    self._check_pose_stream(a, frames[j])
                if stream.append(frames[j:e]):
                    self._flush(stream)
            j = e

    def _note_mask_bits(self, unknown: int, buf: Any) -> None:
        """Counted per decoded frame, said once (a frame whose DataCount does not fit the known
        fields' blocks raises before this and is counted as malformed)."""
        mask = int.from_bytes(bytes(buf[54:56]), "little")
        self.notes.add(
            "calc-unknown-mask-bits",
            f"Calc frames with field mask 0x{mask:04X} set bits 0x{unknown:04X} that no known "
            "field uses: the known fields are decoded, the unknown bits ignored (as Noitom's "
            "library does)",
        )

    def _malformed(self, exc: DecodeError, data: Any) -> None:
        """Count a refused packet; the first refused for its start token says which other
        format it looks like (``stats()["receiver"]["looks_like"]``): the usual cause is a
        receiver set to the wrong format."""
        if exc.kind == "bad-start-token" and self.looks_like is None:
            from ..codecs.framer import formats_starting

            self.looks_like = formats_starting(bytes(data[:16]), besides=self.format) or []
        self.malformed.add(exc.kind, str(exc))

    def _check_pose_stream(self, avatar: int, rec: Any) -> None:
        """Once per BVH stream, on its first frame: say that records made from it have NaN
        positions (no per-joint translation), or that its bone offsets contradict the skeleton
        it is read with (``bvh_convert.offset_mismatch``)."""
        from ..codecs.bvh_convert import offset_mismatch

        self._checked.add(avatar)
        t = rec["translation"]
        if not np.isfinite(t[1:]).all():
            self.notes.add(
                "bvh-no-joint-translation",
                f"avatar {avatar}: the BVH stream carries no per-joint translation (sent without "
                "displacement): records made from it (record, publish) have joint_posi NaN for "
                "every joint but Hips; bone_quat is complete",
            )
            return
        message = offset_mismatch(t, self.skeleton)
        if message is not None:
            self.notes.add("bvh-bone-offsets", f"avatar {avatar}: {message}")

    def _internal_error(self, exc: Exception) -> None:
        self.internal_errors += 1
        if self.internal_errors == 1:
            log.exception("internal error while receiving (counted; receiving on): %s", exc)

    # -- once per batch -----------------------------------------------------------------------
    def _flush(self, stream: Stream) -> None:
        new, start = stream.flush()
        if not new:
            return
        self.frames += new
        if self._callbacks:
            views = stream.ring.views(start, stream.ring.end)
            for callback, avatar in self._callbacks:
                if avatar is not None and avatar != stream.avatar:
                    continue
                for view in views:
                    try:
                        callback(view)
                    except Exception:
                        self._callback_errors += 1
                        if self._callback_errors == 1:
                            log.exception("on_frame callback failed (counted; calling on)")
                now = time.monotonic_ns()
                for view in views:
                    stream.latency.add(now - view["recv_mono_ns"])
        for sub in stream.waiters:
            sub.wake()
        for sub in self._any_subs:
            sub.wake()
        if self._frame_waiters:
            self._check_frame_waiters()

    def _check_frame_waiters(self) -> None:
        keep = []
        for n, avatar, fut in self._frame_waiters:
            if fut.done():
                continue
            have = self.frames if avatar is None else self._frames_of(avatar)
            if have >= n:
                fut.set_result(have)
            else:
                keep.append((n, avatar, fut))
        self._frame_waiters = keep

    def _frames_of(self, avatar: int) -> int:
        stream = self._streams.get(avatar)
        return 0 if stream is None else stream.batch_start

    # -- readers ------------------------------------------------------------------------------
    def subscribe(
        self,
        policy: str = "ring",
        avatar: int | None = None,
        *,
        spill: int | None = None,
        batch: int = 256,
    ) -> Subscription:
        """A reader with its own cursor from now on; ``avatar=None`` reads every avatar."""
        if self._closed:
            raise RuntimeError("receiver is closed")
        sub = Subscription(
            self, policy, avatar, spill=self.spill if spill is None else spill, batch=batch
        )
        self._subs.append(sub)
        if avatar is None:
            self._any_subs.add(sub)
            for stream in self._streams.values():
                sub.attach(stream)
        else:
            sub.attach(self.stream(int(avatar)))
        return sub

    def _detach(self, sub: Subscription) -> None:
        self._any_subs.discard(sub)
        if sub in self._subs:
            self._subs.remove(sub)

    def on_frame(
        self, callback: FrameCallback, avatar: int | None = None
    ) -> Callable[[], None]:
        """Call ``callback(frames)`` from the event loop once per receive batch and avatar.

        ``frames`` is a view into the ring, valid only during the call (copy what you keep).
        A callback that raises is counted and logged once; it never stops the receiver.
        Returns a function that removes the callback.
        """
        entry = (callback, avatar)
        self._callbacks.append(entry)

        def remove() -> None:
            with contextlib.suppress(ValueError):
                self._callbacks.remove(entry)

        return remove

    def latest(self, n: int = 1, avatar: int | None = None) -> np.ndarray:
        """A copy of the newest ``n`` frames of one avatar, or of all avatars merged by receive
        time (``avatar=None``)."""
        if avatar is not None:
            stream = self._streams.get(int(avatar))
            return np.empty(0, self.dtype) if stream is None else stream.ring.last(n)
        parts = [s.ring.last(n) for s in self._streams.values()]
        parts = [p for p in parts if len(p)]
        if not parts:
            return np.empty(0, self.dtype)
        if len(parts) == 1:
            return parts[0]
        out = np.concatenate(parts)
        out = out[np.argsort(out["recv_mono_ns"], kind="stable")]
        return out[-n:] if n > 0 else out[:0]

    async def wait_for_frames(
        self, n: int, timeout: float | None = None, avatar: int | None = None
    ) -> int:
        """Wait until ``n`` frames in total (or of ``avatar``) arrived; returns the count.

        Raises ``TimeoutError`` after ``timeout`` seconds.
        """
        have = self.frames if avatar is None else self._frames_of(avatar)
        if have >= n:
            return have
        fut = asyncio.get_running_loop().create_future()
        self._frame_waiters.append((int(n), avatar, fut))
        try:
            return await asyncio.wait_for(fut, timeout)
        except asyncio.TimeoutError:
            have = self.frames if avatar is None else self._frames_of(avatar)
            raise TimeoutError(
                f"{have} of {n} frames arrived within {timeout} s"
                + (f" (avatar {avatar})" if avatar is not None else "")
            ) from None

    # -- stats --------------------------------------------------------------------------------
    def stats(self) -> dict:
        """Receiver-wide counters and one dict per avatar stream; plain JSON-able values.

        ``streams`` is keyed by avatar index (int keys; ``json.dumps`` writes them as strings).
        """
        now_mono, now_wall = time.monotonic_ns(), time.time_ns()
        receiver: dict[str, Any] = {
            "format": self.format,
            "skeleton": self.skeleton.name,
            "running": self._running,
            "uptime_s": round((now_mono - self._started_mono) / 1e9, 3)
            if self._started_mono
            else 0.0,
            "time_wall_ns": now_wall,
            "frames": self.frames,
            "malformed": self.malformed.as_dict(),
            "malformed_total": self.malformed.total,
            "notes": self.notes.as_dict(),
            "note_messages": dict(self.notes.messages),
            "looks_like": self.looks_like or [],
            "callback_errors": self._callback_errors,
            "internal_errors": self.internal_errors,
            "subscribers": len(self._subs),
            "capacity": self.capacity,
            "spill": self.spill,
            "max_avatars": self.max_avatars,
        }
        if self._udp is not None:
            receiver["udp"] = self._udp.stats()
        if self._tcp is not None:
            receiver["tcp"] = self._tcp.stats()
            receiver["tcp"]["commands"] = self._control.stats()
        return {
            "receiver": receiver,
            "streams": {
                a: s.stats(now_mono)
                for a, s in sorted(self._streams.items())
                if s.announced or s.frames
            },
        }


__all__ = ["DEFAULT_MAX_AVATARS", "Receiver"]

"""The live receiver: transports in, one ring per avatar, subscriptions and callbacks out.

Hot path for Calc over UDP, per datagram: one ``struct.unpack_from`` of the header words that
say the frame's length, avatar and frame number; ``calc.decode_into`` straight into the scratch
slot of that avatar's ring (receive stamps included); commit; the in-order frame-number test.
Everything else (Lost tallies, callbacks, waking readers, ``wait_for_frames``) runs once per
receive batch. Other formats decode into a scratch array and are copied into the rings.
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
from ..errors import MocapstreamError
from ..framenumbers import REORDER_WINDOW, RESTART_JUMP
from ..record import FRAME_DTYPE
from ..skeleton import Skeleton, for_format
from .stats import MalformedCounter, NoteCounter
from .stream import Stream
from .subscription import Subscription
from .udp import DEFAULT_PORT, DEFAULT_RCVBUF, UdpTransport

log = logging.getLogger("mocapstream.live")

FrameCallback = Callable[[np.ndarray], Any]

_DEFAULT_UDP = ("0.0.0.0", DEFAULT_PORT)
#: Streams a receiver makes for avatar indices it sees (``max_avatars``). A stage has a handful
#: of performers, while the avatar index is a u32 any sender may set: each stream's ring is
#: about 20 MB once full at the default capacity, so 16 streams cap that at about 320 MB.
DEFAULT_MAX_AVATARS = 16
_UNSET: Any = object()

# Calc header words at offset 6: u32 DataCount, u32 AvatarIndex, char[32] name, u32 FrameIndex.
_CALC_PEEK = struct.Struct("<II32xI")
_PEEK = calc_batch.PEEK.unpack_from
_FULL_BYTES = calc_batch.FRAME_BYTES
_FULL_PAYLOAD = calc_batch.PAYLOAD_BYTES
_START, _END = calc_batch.START, calc_batch.END
_FULL_MASK = 0xFF
_SRC = calc_batch.SRC
# ufuncs called directly: ndarray.max() / .all() go through a Python wrapper (~0.3 us each)
_MAX = np.maximum.reduce
_ALL = np.logical_and.reduce
_ISFINITE = np.isfinite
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
    each ``block`` subscriber may keep beyond the ring (default = capacity); ``rcvbuf`` bytes
    asked for SO_RCVBUF (granted size in stats); ``sources`` accept UDP datagrams only from these
    hosts; ``multicast_interface`` for joining a group; ``allow_nonfinite`` keeps frames with
    NaN / inf (default: dropped and counted as malformed ``non-finite``); ``skeleton`` the
    sender's segment order, None (default) for the format's own (``skeleton.for_format``: legacy
    for Axis Neuron's bvh-legacy, bvh-string and calc-legacy); ``idle_timeout``,
    ``backoff_initial``, ``backoff_max``, ``on_state`` for TCP; ``reorder_window`` and
    ``restart_jump`` for frame-number accounting (see ``stats.FrameNumbers``); ``preallocate``
    avatar indices whose streams exist from the start (default: avatar 0); other avatars get
    theirs on their first frame, while fewer than ``max_avatars`` streams exist (default
    ``DEFAULT_MAX_AVATARS`` = 16, the preallocated and asked-for ones included): frames of
    further avatars are counted as malformed ``avatar-limit`` and nothing is allocated for them.
    A new stream costs about 0.4 ms on the loop: its ring's pages are faulted in a little ahead
    of the writes as it fills (see ``ring``), not all at once. ``close()`` closes the readers
    and drops every reference back to the receiver, so its rings are freed once it is dropped.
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
        sources: Iterable[str] | None = None,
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
        self.skeleton = for_format(format, skeleton)  # None: the format's own (legacy for
        # Axis Neuron's bvh-legacy, bvh-string, calc-legacy; Axis Studio otherwise)
        self._fmt = _Format(format, self.skeleton, rotation_order, allow_nonfinite)
        self.format = format
        self.dtype: np.dtype = self._fmt.dtype
        self._poses = self.dtype != FRAME_DTYPE  # a BVH format: poses, not records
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
        self._udp_args = udp
        self._tcp_args = tcp
        self._udp_opts = {
            "rcvbuf": rcvbuf,
            "sources": sources,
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
            self._decode_into = self._fmt.module.decode_into
            # 64 staged frames (330 KiB) stay in cache; 256 measured 2-3x slower per frame
            self._batch = CalcBatch(
                min(64, max_batch, max(1, self.capacity // 2)), allow_nonfinite=allow_nonfinite
            )
            # per staging row, made once: its payload words as a (1, n) block and a row, and
            # its Lost words (the 1-frame decode path)
            words, w0, w1 = self._batch.words, calc_batch.HEADER // 4, _FULL_BYTES // 4
            rows = range(self._batch.max_frames)
            self._payload_blocks = [words[j : j + 1, w0:w1] for j in rows]
            self._payload_rows = [block[0] for block in self._payload_blocks]
            self._lost_words_rows = [
                row[calc_batch.LOST_COL :: calc_batch.BLOCK_WORDS] for row in self._payload_rows
            ]
            self._finite_one = np.empty(calc_batch.N_FLOAT, dtype=bool)

    # -- lifecycle ----------------------------------------------------------------------------
    async def start(self) -> Receiver:
        if self._running:
            return self
        loop = asyncio.get_running_loop()
        # not kept on self: a bound method held by its own object is a reference cycle
        sink = self._on_calc if self._batch is not None else self._on_generic
        for avatar in self._preallocate:
            if avatar not in self._streams:
                self._new_stream(avatar).announced = False
        self._started_mono, self._started_wall = time.monotonic_ns(), time.time_ns()
        if self._udp_args is not None:
            host, port = self._udp_args
            self._udp = UdpTransport(
                host,
                port,
                sink,
                self._end_batch,
                drain_hook=None if self._batch is None else self._drain_calc,
                **self._udp_opts,
            )
            self._udp.open(loop)
            self.malformed.where = f"udp {host}:{self._udp.bound_address[1]}"
        if self._tcp_args is not None:
            from .tcp import TcpClient

            host, port = self._tcp_args
            self._tcp = TcpClient(
                host,
                port,
                self._fmt.framer,
                sink,
                self._end_batch,
                self.malformed.add,
                **self._tcp_opts,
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

    @property
    def avatars(self) -> list[int]:
        return sorted(a for a, s in self._streams.items() if s.announced or s.frames)

    def stream(self, avatar: int) -> Stream:
        stream = self._streams.get(avatar) or self._new_stream(avatar)
        stream.announced = True
        return stream

    # -- hot path -----------------------------------------------------------------------------
    def _new_stream(self, avatar: int) -> Stream:
        scratch = self._batch.max_frames if self._batch is not None else 1
        stream = Stream(avatar, self.dtype, self.capacity, scratch=scratch, **self._stream_opts)
        if self._batch is not None:
            f0 = calc_batch.FLOAT0
            stream.float_words = stream.words[:, f0 : f0 + calc_batch.N_FLOAT]
            stream.float_values = stream.float_words.view(np.float32)
        self._streams[avatar] = stream
        for sub in self._any_subs:
            sub._attach(stream)
        return stream

    def _admit(self, avatar: int, name: str) -> Stream | None:
        """The stream for a new avatar's decoded frame, or None (the frame counted as
        ``avatar-limit``) when ``max_avatars`` streams exist: a flood of avatar indices must not
        allocate a ring for each."""
        if len(self._streams) >= self.max_avatars:
            self.malformed.add(
                "avatar-limit",
                f"a frame of avatar {avatar} while {len(self._streams)} avatar streams exist "
                f"(max_avatars={self.max_avatars}); its frames are not kept",
            )
            return None
        stream = self._new_stream(avatar)
        stream.rename(name)
        return stream

    def _on_calc(self, buf: Any, n: int, recv_mono_ns: int, recv_wall_ns: int) -> None:
        """One Calc datagram (or one TCP frame) of ``n`` bytes at the start of ``buf``.

        A full-body PNS frame (nearly every live frame) is only checked and staged here; the
        batch decodes at the end of the receive batch. Anything else decodes now, after the
        staged frames (so a stream's frames stay in arrival order).
        """
        try:
            if n == _FULL_BYTES:
                h = _PEEK(buf, 0)
                if is_full_pns(h, n):
                    if self._batch.add(buf, h[3], h[4], recv_mono_ns, recv_wall_ns):
                        self._decode_batch()
                    return
            if self._batch.k:
                self._decode_batch()
            if n >= 64 and (unknown := unknown_mask_bits(buf)):
                self._generic(bytes(buf[:n]), recv_mono_ns, recv_wall_ns)
                self._note_mask_bits(unknown, buf)  # decoded: a note, not a malformed frame
                return
            if n >= 64:
                count, avatar, number = _CALC_PEEK.unpack_from(buf, 6)
                stream = self._streams.get(avatar)
                # An unknown avatar takes the generic path, which decodes before it creates a
                # stream: a garbage datagram must not allocate a ring for a phantom avatar.
                if count + 64 == n and stream is not None:
                    ring = stream.ring
                    self._decode_into(
                        buf[:n],
                        ring.slots[ring.end % ring.size],
                        recv_mono_ns=recv_mono_ns,
                        recv_wall_ns=recv_wall_ns,
                        skeleton=self.skeleton,
                        allow_nonfinite=self._allow_nonfinite,
                    )
                    stream.commit()
                    if buf[14:46] != stream.name_raw:
                        self._rename(stream, buf)
                    numbers = stream.numbers
                    if number == numbers.last + 1:
                        numbers.last = number
                    else:
                        numbers.irregular(number)
                    if ring.end - stream.batch_start >= stream.flush_every:
                        self._flush(stream)
                    return
            self._generic(bytes(buf[:n]), recv_mono_ns, recv_wall_ns)
        except DecodeError as exc:
            self._malformed(exc, buf[:n])
        except Exception as exc:  # a bug must not stop the receiver; count and log it once
            self._internal_error(exc)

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

    def _drain_calc(self, sock: Any, max_batch: int) -> tuple[int, int]:
        """The UDP hot loop for Calc, fused: receive each datagram straight into the next
        staging row, stamp it, and stage it when its header says full-body PNS; anything else
        goes through ``_on_calc``. Returns (datagrams, bytes)."""
        batch = self._batch
        rows, full = batch.rows, batch.max_frames
        add_avatar, add_frame = batch.avatars.append, batch.frames.append
        add_mono, add_wall = batch.mono.append, batch.wall.append
        recv_into = sock.recv_into
        mono, wall, peek = time.monotonic_ns, time.time_ns, _PEEK
        k = batch.k
        count = nbytes = 0
        for _ in range(max_batch):
            buf = rows[k]
            try:
                n = recv_into(buf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                self._udp._socket_error(exc)
                break
            tm = mono()
            tw = wall()
            count += 1
            nbytes += n
            if n == _FULL_BYTES:
                h = peek(buf, 0)
                # calc_batch.is_full_pns, inlined: this loop runs once per datagram
                if (
                    h[0] == _START
                    and h[7] == _END
                    and h[2] == _FULL_PAYLOAD
                    and h[1] >= 2
                    and h[5] == 1
                    and h[6] == _FULL_MASK
                ):
                    add_avatar(h[3])
                    add_frame(h[4])
                    add_mono(tm)
                    add_wall(tw)
                    k += 1
                    if k == full:
                        batch.k = k
                        self._decode_batch()
                        k = 0
                    continue
            batch.k = k
            self._on_calc(buf, n, tm, tw)
            k = batch.k
        batch.k = k
        return count, nbytes

    def _malformed(self, exc: DecodeError, data: Any) -> None:
        """Count a refused packet; the first refused for its start token says which other
        format it looks like (``stats()["receiver"]["looks_like"]``): the usual cause is a
        receiver set to the wrong format."""
        if exc.kind == "bad-start-token" and self.looks_like is None:
            from ..codecs.framer import formats_starting

            self.looks_like = formats_starting(bytes(data[:16]), besides=self.format) or []
        self.malformed.add(exc.kind, str(exc))

    def _on_generic(self, buf: Any, n: int, recv_mono_ns: int, recv_wall_ns: int) -> None:
        try:
            self._generic(bytes(buf[:n]), recv_mono_ns, recv_wall_ns)
        except DecodeError as exc:
            self._malformed(exc, buf[:n])
        except Exception as exc:
            self._internal_error(exc)

    @staticmethod
    def _rename(stream: Stream, buf: Any) -> None:
        """A Calc frame whose AvatarName field differs from the stream's last one."""
        raw = bytes(buf[14:46])
        stream.rename(_name(raw), raw)

    def _generic(self, data: bytes, recv_mono_ns: int, recv_wall_ns: int) -> None:
        frames, names = self._fmt.decode(data)
        records = frames.view(np.dtype((np.void, frames.dtype.itemsize)))
        for j, rec in enumerate(frames):
            avatar = int(rec["avatar"])
            name = names.get(avatar) if names else None
            stream = self._streams.get(avatar)
            if stream is None:
                stream = self._admit(avatar, name or "")
                if stream is None:
                    continue
            elif name is not None and name != stream.name:
                stream.rename(name)
            ring = stream.ring
            i = ring.end % ring.size
            ring.vbuf[i] = records[j]
            stream.mono[i] = recv_mono_ns
            stream.wall[i] = recv_wall_ns
            number = int(rec["frame"])
            if number < 0:  # no frame index on this wire: numbered by arrival
                stream.frame_field[i] = ring.end
                stream.by_arrival = True
            stream.commit()
            stream.numbers.note(number)
            if self._poses and avatar not in self._checked:
                self._check_pose_stream(avatar, rec)
            if ring.end - stream.batch_start >= stream.flush_every:
                self._flush(stream)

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

    def _decode_batch(self) -> None:
        """Decode the staged full PNS frames straight into their rings, per avatar in order."""
        batch = self._batch
        k = batch.k
        try:
            avatars = batch.avatars
            first = avatars[0]
            if k == 1:  # one datagram per wake-up: the usual case below ~20k frames/s
                stream = self._streams.get(first)
                if stream is None:
                    self._write_mixed()
                else:
                    self._write_one(stream)
            elif avatars.count(first) == k:
                self._write_rows(first, None)
            else:
                self._write_mixed()
            # the avatar names the batch's last frame of each avatar carries
            rows, streams = batch.rows, self._streams
            if avatars.count(first) == k:
                last: Any = ((first, k - 1),)
            else:
                last = {a: j for j, a in enumerate(avatars)}.items()
            for avatar, j in last:
                stream = streams.get(avatar)
                if stream is not None and rows[j][14:46] != stream.name_raw:
                    self._rename(stream, rows[j])
        except Exception as exc:
            self._internal_error(exc)
        finally:
            batch.clear()

    def _write_mixed(self) -> None:
        """Several avatars in one batch (several performers), in arrival order: each row
        straight into its avatar's ring when every avatar has a stream; else all rows at once
        into the batch's own scratch, then copied (a new avatar's ring exists only once one of
        its frames decoded)."""
        batch = self._batch
        k = batch.k
        streams = self._streams
        if all(a in streams for a in batch.avatars):
            # every performer known (nearly always): each row straight into its ring, in
            # arrival order, without the scratch copy
            touched = set()
            for j, avatar in enumerate(batch.avatars):
                stream = streams[avatar]
                if self._decode_one(stream, j):
                    touched.add(stream)
            for stream in touched:
                if stream.ring.end - stream.batch_start >= stream.flush_every:
                    self._flush(stream)
            return
        floats, lost = batch.floats[:k], batch.lost[:k]
        bad = decode_rows(batch.payload(), floats, lost, allow_nonfinite=self._allow_nonfinite)
        bad_rows = () if bad is None else set(np.flatnonzero(bad).tolist())
        pack, item = _FIXED.pack_into, self._itemsize
        touched = set()
        for j in range(k):
            if j in bad_rows:
                self._reject(batch.frame_bytes(j), batch.mono[j], batch.wall[j])
                continue
            avatar = batch.avatars[j]
            stream = self._streams.get(avatar)
            if stream is None:
                stream = self._admit(avatar, _name(batch.stage[j, 14:46]))
                if stream is None:
                    continue
            ring = stream.ring
            i = ring.end % ring.size
            stream.float_words[i] = floats[j]
            stream.lost_field[i] = lost[j]
            f = batch.frames[j]
            pack(stream.bytes, i * item, f, batch.mono[j], batch.wall[j], avatar)
            stream.commit_many(1)
            fn = stream.numbers
            if f == fn.last + 1:
                fn.last = f
            else:
                fn.irregular(f)
            touched.add(stream)
        for stream in touched:
            if stream.ring.end - stream.batch_start >= stream.flush_every:
                self._flush(stream)

    def _reject(self, data: bytes, recv_mono_ns: int, recv_wall_ns: int) -> None:
        """A staged frame failed a vectorised check: the codec says exactly why."""
        try:
            self._generic(data, recv_mono_ns, recv_wall_ns)
        except DecodeError as exc:
            self._malformed(exc, data)

    def _write_one(self, stream: Stream) -> None:
        """A batch of one staged frame (one datagram per wake-up: the usual case below ~20k
        frames/s): ``_write_rows`` without the lists and the wrap handling."""
        if self._decode_one(stream, 0):
            if stream.ring.end - stream.batch_start >= stream.flush_every:
                self._flush(stream)

    def _decode_one(self, stream: Stream, j: int) -> bool:
        """Decode staged row ``j`` straight into the scratch slot of its (existing) stream and
        commit it; False when it was rejected (counted as malformed). A 1-frame scratch run
        never wraps: the scratch slot is always below ``ring.size``."""
        batch = self._batch
        ring = stream.ring
        i = ring.end % ring.size
        tm, tw = batch.mono[j], batch.wall[j]
        # The same gather and checks as ``decode_rows``, with fewer numpy calls; it only ever
        # accepts a frame: anything it doubts (a Lost word above 1, a non-finite float) is
        # decided by ``decode_rows`` itself, so verdicts and bytes stay exactly the codec's.
        float_row = stream.float_words[i]
        self._payload_rows[j].take(_SRC, out=float_row, mode="clip")
        lost_words = self._lost_words_rows[j]
        ok = _MAX(lost_words) <= 1
        if ok:
            stream.lost_field[i][...] = lost_words
            if not self._allow_nonfinite:
                ok = bool(_ALL(_ISFINITE(stream.float_values[i], out=self._finite_one)))
        if not ok:
            bad = decode_rows(
                self._payload_blocks[j],
                stream.float_words[i : i + 1],
                stream.lost_field[i : i + 1],
                allow_nonfinite=self._allow_nonfinite,
            )
            if bad is not None:
                self._reject(batch.frame_bytes(j), tm, tw)
                return False
        f = batch.frames[j]
        _FIXED.pack_into(stream.bytes, i * self._itemsize, f, tm, tw, stream.avatar)
        stream.commit_many(1)
        fn = stream.numbers
        if f == fn.last + 1:
            fn.last = f
        else:
            fn.irregular(f)
        return True

    def _write_rows(self, avatar: int, rows: list[int] | None) -> None:
        """Decode staged rows of one avatar into the scratch slots of its ring and commit."""
        batch = self._batch
        stream = self._streams.get(avatar)
        if stream is None:  # a new avatar: validate before its ring exists (see _write_mixed)
            self._write_mixed()
            return
        payload = batch.payload()
        if rows is None:
            numbers, mono, wall = batch.frames, batch.mono, batch.wall
        else:
            payload = payload[rows]
            numbers = [batch.frames[j] for j in rows]
            mono = [batch.mono[j] for j in rows]
            wall = [batch.wall[j] for j in rows]
        ring = stream.ring
        m = len(numbers)
        i0 = ring.end % ring.size
        i1 = i0 + m
        if i1 <= ring.size:
            bad = decode_rows(
                payload,
                stream.float_words[i0:i1],
                stream.lost_field[i0:i1],
                allow_nonfinite=self._allow_nonfinite,
            )
        else:  # the scratch run wraps around the end of the array
            cut = ring.size - i0
            bad0 = decode_rows(
                payload[:cut],
                stream.float_words[i0:],
                stream.lost_field[i0:],
                allow_nonfinite=self._allow_nonfinite,
            )
            bad1 = decode_rows(
                payload[cut:],
                stream.float_words[: m - cut],
                stream.lost_field[: m - cut],
                allow_nonfinite=self._allow_nonfinite,
            )
            if bad0 is not None or bad1 is not None:
                bad = np.concatenate(
                    [np.zeros(cut, bool) if bad0 is None else bad0,
                     np.zeros(m - cut, bool) if bad1 is None else bad1]
                )
            else:
                bad = None
        if bad is not None:  # rare: let the codec name each bad frame, redo the good ones
            index = list(range(batch.k)) if rows is None else rows
            good = [j for j, b in zip(index, bad.tolist(), strict=True) if not b]
            for j, b in zip(index, bad.tolist(), strict=True):
                if b:
                    self._reject(batch.frame_bytes(j), batch.mono[j], batch.wall[j])
            if good:
                self._write_rows(avatar, good)
            return
        # frame, recv_mono_ns, recv_wall_ns, avatar: one C call per frame, no numpy
        pack, raw, item, size = _FIXED.pack_into, stream.bytes, self._itemsize, ring.size
        i = i0
        for f, tm, tw in zip(numbers, mono, wall, strict=True):
            pack(raw, (i % size) * item, f, tm, tw, avatar)
            i += 1
        stream.commit_many(m)
        fn = stream.numbers
        for f in numbers:
            if f == fn.last + 1:
                fn.last = f
            else:
                fn.irregular(f)
        if ring.end - stream.batch_start >= stream.flush_every:
            self._flush(stream)

    def _internal_error(self, exc: Exception) -> None:
        self.internal_errors += 1
        if self.internal_errors == 1:
            log.exception("internal error while receiving (counted; receiving on): %s", exc)

    # -- once per batch -----------------------------------------------------------------------
    def _end_batch(self) -> None:
        if self._batch is not None and self._batch.k:
            self._decode_batch()
        try:
            for stream in self._streams.values():
                if stream.batch_start != stream.ring.end:
                    self._flush(stream)
        except Exception as exc:
            self._internal_error(exc)

    def _flush(self, stream: Stream) -> None:
        start = max(stream.batch_start, stream.ring.start)
        new = stream.ring.end - stream.batch_start
        if not stream.flush():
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
            sub._wake()
        for sub in self._any_subs:
            sub._wake()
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
                sub._attach(stream)
        else:
            sub._attach(self.stream(int(avatar)))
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
        return {
            "receiver": receiver,
            "streams": {
                a: s.stats(now_mono)
                for a, s in sorted(self._streams.items())
                if s.announced or s.frames
            },
        }


__all__ = ["DEFAULT_MAX_AVATARS", "Receiver"]

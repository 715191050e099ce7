"""Cut a byte stream (TCP) or a datagram into whole frames, surviving any garbage.

Binary formats: a frame starts with its 2-byte start token; the codec's
``frame_length(buf, offset)`` checks the header (end token at +62 included) and says how long the
frame is. Anything that is not a valid frame start is skipped one scan at a time and counted, so
the framer never gives up and never raises for what the stream holds. Axis Studio's "Advanced"
BVH frames (``CCCC``, u32 length, gzip payload) are recognised, counted and skipped by their
length as unsupported rather than as garbage. ``bvh-string`` is text cut at the ``||`` delimiter.
MocapApi's command frames (``DF D4 4A 00``, u32 length, JSON, ``DF E4``: ``codecs.command``),
which share the TCP connection with the binary formats' frames, are cut whole and handed up
in ``commands`` (``take_commands()``), not returned as frames nor skipped as garbage; one whose
trailer is wrong is counted under its kind and skipped.

A frame cut short costs that frame only. The binary formats end with no token of their own, so
each frame's bytes are searched for a start token with a valid header (start token, end token at
+62, sane fields); if there is one, the frame was cut short there: it is dropped (``errors``
"too-short", its bytes counted in ``skipped_bytes``) and framing goes on at that start token, so
the next whole frame is decoded. A frame that ends where the bytes read so far end, with a start
token among its last 63 bytes, is held until the next bytes tell (``finish`` takes it when the
connection ends). Not told apart: a frame cut in its last 63 bytes right before another frame
cut inside its header (no whole header inside the first one's bytes), and a whole frame whose
payload happens to hold a complete valid header.

Memory is bounded: at most ``max_buffer`` bytes are held; a frame that claims more is dropped.
The buffer is a bytearray with a read offset, compacted when the consumed part grows, so many
small frames per read cost O(n).
"""

from __future__ import annotations

import re
import struct
from collections import Counter

from . import command as _command
from .errors import DecodeError, Oversized, TooShort
from .registry import FORMATS
from .registry import get as _get_codec

#: Start tokens of the binary formats (first 2 bytes of a frame), from the codec registry.
START_TOKENS: dict[str, bytes] = {c.name: c.start_token for c in FORMATS.values() if not c.text}
#: Axis Studio's "Advanced" BVH broadcast: b"CCCC", u32 little-endian payload length, gzip.
ADVANCED_TOKEN = b"CCCC"
ADVANCED_HEADER = 8
GZIP_MAGIC = b"\x1f\x8b"
TEXT_DELIMITER = b"||"

_COMPACT_AT = 1 << 16


def formats_starting(head: bytes, *, besides: str = "") -> list[str]:
    """Formats whose frames start the way ``head`` does, other than ``besides``: what a packet
    refused for a bad start token probably is (a receiver set to the wrong format). Printable
    text is taken for the text formats (Axis Neuron's string BVH broadcast)."""
    names = [c.name for c in FORMATS.values()
             if c.name != besides and not c.text and head.startswith(c.start_token)]
    if not names and head and all(32 <= b < 127 or b in (9, 10, 13) for b in head):
        names = [c.name for c in FORMATS.values() if c.text and c.name != besides]
    return names


class Framer:
    """Incremental framer: ``feed(bytes) -> [frame bytes, ...]``; never raises for content.

    Attributes: ``skipped_bytes`` (garbage skipped while resynchronising), ``errors`` (a Counter
    of DecodeError kinds met at would-be frame starts, plus "unsupported" for Advanced BVH
    frames and "oversized"), ``frames`` (frames returned), ``unsupported_frames`` /
    ``unsupported_bytes``, ``buffered`` (bytes held), ``max_buffer``, ``commands`` (whole
    command frames cut since the last ``take_commands()``; whoever takes them counts them).
    """

    def __init__(self, name: str, *, max_buffer: int = 1 << 20) -> None:
        codec = _get_codec(name)
        if max_buffer < 1024:
            raise ValueError("max_buffer must be at least 1024 bytes")
        self.name = name
        self.max_buffer = max_buffer
        self.text = codec.text
        self._start = codec.start_token
        self._frame_length = None if self.text else codec.frame_length
        self._buf = bytearray()
        self._pos = 0
        self._discard = 0  # bytes of an unsupported frame still to skip
        self._overflow = False  # text: inside an over-long frame, skipping to its "||"
        self._scanned = 1  # bytes after the frame start at _pos already searched for a cut
        self._final = False  # split(): no more bytes will come
        # the start token's search: a compiled literal runs several times faster than find()
        self._find = re.compile(re.escape(self._start)).search if self._start else None
        self._cut_n = 0  # the length the header at the last cut declared
        self._cut_command = False  # the last cut was at a command frame, not a data frame
        self.skipped_bytes = 0
        self.unsupported_frames = 0
        self.unsupported_bytes = 0
        self.frames = 0
        self.errors: Counter[str] = Counter()
        self.commands: list[bytes] = []

    @property
    def buffered(self) -> int:
        return len(self._buf) - self._pos

    def reset(self) -> None:
        """Forget buffered bytes (a new connection); counters are kept."""
        self._buf.clear()
        self._pos = 0
        self._scanned = 1
        self._discard = 0
        self._overflow = False

    def take_commands(self) -> list[bytes]:
        """The command frames cut since the last call (each whole, framing checked)."""
        out, self.commands = self.commands, []
        return out

    def split(self, datagram: bytes) -> list[bytes]:
        """Frames of one datagram on its own: a partial frame at its end is skipped, not kept.
        (Command frames do not travel over UDP: one met here is counted, not kept.)"""
        held = len(self.commands)
        saved = (self._buf, self._pos, self._discard, self._overflow, self._scanned)
        self._buf, self._pos, self._discard, self._overflow = bytearray(), 0, 0, False
        self._scanned, self._final = 1, True
        try:
            out = self.feed(datagram)
            rest = bytes(self._buf[self._pos:])
            if self.text and rest.strip():
                out.append(rest.strip())  # a text datagram may omit the final "||"
                self.frames += 1
            else:
                self.skipped_bytes += len(rest)
            return out
        finally:
            self._buf, self._pos, self._discard, self._overflow, self._scanned = saved
            self._final = False
            del self.commands[held:]

    def finish(self) -> list[bytes]:
        """No more bytes will come (the connection ended): the frames still held that are
        whole. A frame whose last bytes hold a start token is held until the bytes after it
        show whether a frame started there; at the end it is taken. What is left is a cut
        frame (``buffered``)."""
        if self.text:
            return []
        self._final = True
        out: list[bytes] = []
        try:
            self._feed_binary(out)
        finally:
            self._final = False
        self.frames += len(out)
        return out

    def feed(self, data: bytes | bytearray | memoryview) -> list[bytes]:
        """Add bytes; return every frame completed by them, in order."""
        data = memoryview(data).cast("B") if not isinstance(data, (bytes, bytearray)) else data
        if self._discard:
            k = min(self._discard, len(data))
            self._discard -= k
            self.unsupported_bytes += k
            data = data[k:]
        self._buf += data
        out: list[bytes] = []
        if self.text:
            self._feed_text(out)
        else:
            self._feed_binary(out)
        self.frames += len(out)
        self._compact()
        return out

    # --- binary ---------------------------------------------------------------------------

    def _skip(self, n: int) -> None:
        self._pos += n
        self._scanned = 1
        self.skipped_bytes += n

    def _cut_at(self, buf: bytearray, pos: int, n: int) -> int | None:
        """Where a frame starts inside the ``n`` bytes the header at ``pos`` claims (the frame
        there was cut short), -1 if nowhere in the bytes held, None if it cannot be told yet (a
        start token whose header is not all here). Resumes where the last call stopped."""
        find, flen = self._find, self._frame_length
        end = min(pos + n + 1, len(buf))  # a token starting at pos + n - 1 at the latest
        i = pos + self._scanned
        command = self._command_inside(buf, max(pos + 1, i - 3), end)
        if command == -1:
            return None  # a command frame may be arriving: tell once it is whole
        if command is not None:  # a command frame interleaved after a cut data frame
            end = command + 1  # a data frame starting before it still cuts first
        self._cut_command = False
        while True:
            hit = find(buf, i, end)
            i = -1 if hit is None else hit.start()
            if i < 0 and command is not None:
                self._cut_command = True
                return command
            if i < 0:
                self._scanned = max(1, end - 1 - pos)
                if end == len(buf) and end - 1 > pos and buf[end - 1] == self._start[0]:
                    return None  # the last byte held may begin a start token
                return -1
            try:
                m = flen(buf, i)
            except Exception:  # not a frame start (a DecodeError, or a codec bug)
                i += 1
                continue
            if m is None:
                self._scanned = i - pos
                return None
            self._cut_n = m
            return i

    @staticmethod
    def _command_inside(buf: bytearray, start: int, end: int) -> int | None:
        """The first whole, well-framed command frame starting in ``buf[start:end]`` (its
        header's length within the cap and its trailer where the length says), -1 while one may
        still be arriving (its header or body not all held, or the bytes held end with the
        start of a header), else None: a frame's floats rarely hold all of that by chance."""
        head = _command.COMMAND_HEAD
        at = buf.find(head, start, end)
        while at >= 0:
            try:
                m = _command.frame_length(buf, at)
            except DecodeError:
                m = 0
            if m is None or (m and at + m > len(buf)):
                return -1  # its header or its body is not all here yet: cannot tell
            if m and buf[at + m - 2:at + m] == _command.COMMAND_TRAILER:
                return at
            at = buf.find(head, at + 1, end)
        tail = bytes(buf[max(start, len(buf) - 3):])  # the bytes held may begin a command
        if end == len(buf) + 1 or end >= len(buf):
            for k in range(len(tail), 0, -1):
                if head.startswith(tail[-k:]):
                    return -1
        return None

    def _resync(self, buf: bytearray, pos: int) -> None:
        """Skip from ``pos`` to the next possible frame start (start token or ``CCCC``).

        The ``CCCC`` search is bounded by the next start token, so a buffer full of false
        start tokens still costs linear time.
        """
        end = len(buf)
        nxt = buf.find(self._start, pos + 1)
        bound = end if nxt < 0 else nxt + 3
        adv = buf.find(ADVANCED_TOKEN, pos + 1, bound)
        cmd = buf.find(_command.COMMAND_TOKEN, pos + 1, bound)
        cand = [i for i in (nxt, adv, cmd) if i >= 0]
        if cand:
            self._skip(min(cand) - pos)
        else:
            # Keep the last 3 bytes: they may begin a token that the next read completes.
            self._skip(end - pos - min(3, end - pos - 1))

    def _feed_binary(self, out: list[bytes]) -> None:
        buf = self._buf
        start0, start1 = self._start[0], self._start[1]
        flen = self._frame_length
        checked = -1  # a position whose header was checked (where a cut frame was cut)
        checked_n = 0
        while True:
            pos = self._pos
            avail = len(buf) - pos
            if avail < 2:
                return
            if buf[pos] == start0 and buf[pos + 1] == start1:
                try:
                    n = checked_n if pos == checked else flen(buf, pos)
                except DecodeError as e:
                    self.errors[e.kind] += 1
                    self._resync(buf, pos)
                    continue
                except Exception:  # a codec bug must not kill the stream
                    self.errors["malformed"] += 1
                    self._resync(buf, pos)
                    continue
                if n is None:
                    return  # header incomplete
                if n > self.max_buffer:
                    self.errors[Oversized.kind] += 1
                    self._resync(buf, pos)
                    continue
                cut = self._cut_at(buf, pos, n)
                if cut is not None and cut > 0:  # a frame starts inside this one: cut short
                    self.errors[TooShort.kind] += 1
                    self._skip(cut - pos)
                    checked, checked_n = (-1, 0) if self._cut_command else (cut, self._cut_n)
                    continue
                if avail < n or (cut is None and not self._final):
                    return  # wait for the rest, or to tell (bounded: n <= max_buffer)
                out.append(bytes(buf[pos:pos + n]))
                self._pos = pos + n
                self._scanned = 1
                continue
            if buf[pos] == 0xDF and buf[pos + 1] == 0xD4:
                try:
                    n = _command.frame_length(buf, pos)
                except DecodeError as e:
                    self.errors[e.kind] += 1
                    self._resync(buf, pos)
                    continue
                if n is None or avail < n:
                    return  # wait for the rest (bounded by command.MAX_PAYLOAD)
                if buf[pos + n - 2:pos + n] != _command.COMMAND_TRAILER:
                    self.errors[_command.BadCommandTrailer.kind] += 1
                    self._resync(buf, pos)
                    continue
                self.commands.append(bytes(buf[pos:pos + n]))
                self._pos = pos + n
                self._scanned = 1
                continue
            if buf[pos] == 0x43 and buf.startswith(ADVANCED_TOKEN[: min(avail, 4)], pos):
                if avail < ADVANCED_HEADER + 2:
                    return  # could be an Advanced frame: wait for its header
                (length,) = struct.unpack_from("<I", buf, pos + 4)
                magic = buf[pos + ADVANCED_HEADER:pos + ADVANCED_HEADER + 2]
                if magic == GZIP_MAGIC and ADVANCED_HEADER + length <= self.max_buffer:
                    total = ADVANCED_HEADER + length
                    held = min(total, avail)
                    self.errors["unsupported"] += 1
                    self.unsupported_frames += 1
                    self.unsupported_bytes += held
                    self._pos = pos + held
                    self._scanned = 1
                    self._discard = total - held  # the rest arrives in later reads
                    continue
            self._resync(buf, pos)

    # --- text (bvh-string) ----------------------------------------------------------------

    def _feed_text(self, out: list[bytes]) -> None:
        buf = self._buf
        while True:
            i = buf.find(TEXT_DELIMITER, self._pos)
            if i < 0:
                break
            if self._overflow:  # the tail of an over-long frame: drop it with its delimiter
                self._skip(i + 2 - self._pos)
                self._overflow = False
                continue
            frame = bytes(buf[self._pos:i]).strip()
            self._pos = i + 2
            if frame:
                out.append(frame)
        if self.buffered > self.max_buffer or (self._overflow and self.buffered > 1):
            # No delimiter in max_buffer bytes: not a frame. Keep one byte (a possible "|").
            if not self._overflow:
                self.errors[Oversized.kind] += 1
                self._overflow = True
            self._skip(self.buffered - 1)

    def _compact(self) -> None:
        if self._pos and (self._pos >= _COMPACT_AT or self._pos * 2 >= len(self._buf)):
            del self._buf[: self._pos]
            self._pos = 0
        if self.buffered > self.max_buffer:  # cannot happen for binary formats; keep the bound
            self.errors[Oversized.kind] += 1
            self._skip(self.buffered - self.max_buffer)
            del self._buf[: self._pos]
            self._pos = 0


__all__ = ["ADVANCED_TOKEN", "START_TOKENS", "Framer", "formats_starting"]

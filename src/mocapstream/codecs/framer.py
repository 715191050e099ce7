"""Cut a byte stream (TCP) or a datagram into whole frames, surviving any garbage.

Binary formats: a frame starts with its 2-byte start token; the codec's
``frame_length(buf, offset)`` checks the header (end token at +62 included) and says how long the
frame is. Anything that is not a valid frame start is skipped one scan at a time and counted, so
the framer never gives up and never raises for what the stream holds. Axis Studio's "Advanced"
BVH frames (``CCCC``, u32 length, gzip payload) are recognised, counted and skipped by their
length as unsupported rather than as garbage. ``bvh-string`` is text cut at the ``||`` delimiter.

Memory is bounded: at most ``max_buffer`` bytes are held; a frame that claims more is dropped.
The buffer is a bytearray with a read offset, compacted when the consumed part grows, so many
small frames per read cost O(n).
"""

from __future__ import annotations

import importlib
import struct
from collections import Counter

from .errors import DecodeError, Oversized

#: Start tokens of the binary formats (first 2 bytes of a frame).
START_TOKENS: dict[str, bytes] = {
    "calc": b"\xcf\xdc",
    "calc-legacy": b"\xff\x88",
    "bvh": b"\xff\xdd",
    "bvh-legacy": b"\xff\xdd",
}
#: Axis Studio's "Advanced" BVH broadcast: b"CCCC", u32 little-endian payload length, gzip.
ADVANCED_TOKEN = b"CCCC"
ADVANCED_HEADER = 8
GZIP_MAGIC = b"\x1f\x8b"
TEXT_DELIMITER = b"||"

_COMPACT_AT = 1 << 16


def _frame_length_of(name: str):
    from . import FORMATS

    module = importlib.import_module(f"{__package__}.{FORMATS[name]}")
    return module.frame_length


class Framer:
    """Incremental framer: ``feed(bytes) -> [frame bytes, ...]``; never raises for content.

    Attributes: ``skipped_bytes`` (garbage skipped while resynchronising), ``errors`` (a Counter
    of DecodeError kinds met at would-be frame starts, plus "unsupported" for Advanced BVH
    frames and "oversized"), ``frames`` (frames returned), ``unsupported_frames`` /
    ``unsupported_bytes``, ``buffered`` (bytes held), ``max_buffer``.
    """

    def __init__(self, name: str, *, max_buffer: int = 1 << 20) -> None:
        from . import FORMATS

        if name not in FORMATS:
            raise ValueError(f"unknown format {name!r}; known: {', '.join(FORMATS)}")
        if max_buffer < 1024:
            raise ValueError("max_buffer must be at least 1024 bytes")
        self.name = name
        self.max_buffer = max_buffer
        self.text = name == "bvh-string"
        self._start = START_TOKENS.get(name, b"")
        self._frame_length = None if self.text else _frame_length_of(name)
        self._buf = bytearray()
        self._pos = 0
        self._discard = 0  # bytes of an unsupported frame still to skip
        self._overflow = False  # text: inside an over-long frame, skipping to its "||"
        self.skipped_bytes = 0
        self.unsupported_frames = 0
        self.unsupported_bytes = 0
        self.frames = 0
        self.errors: Counter[str] = Counter()

    @property
    def buffered(self) -> int:
        return len(self._buf) - self._pos

    def reset(self) -> None:
        """Forget buffered bytes (a new connection); counters are kept."""
        self._buf.clear()
        self._pos = 0
        self._discard = 0
        self._overflow = False

    def split(self, datagram: bytes) -> list[bytes]:
        """Frames of one datagram on its own: a partial frame at its end is skipped, not kept."""
        saved = (self._buf, self._pos, self._discard, self._overflow)
        self._buf, self._pos, self._discard, self._overflow = bytearray(), 0, 0, False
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
            self._buf, self._pos, self._discard, self._overflow = saved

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
        self.skipped_bytes += n

    def _resync(self, buf: bytearray, pos: int) -> None:
        """Skip from ``pos`` to the next possible frame start (start token or ``CCCC``).

        The ``CCCC`` search is bounded by the next start token, so a buffer full of false
        start tokens still costs linear time.
        """
        end = len(buf)
        nxt = buf.find(self._start, pos + 1)
        adv = buf.find(ADVANCED_TOKEN, pos + 1, end if nxt < 0 else nxt + 3)
        cand = [i for i in (nxt, adv) if i >= 0]
        if cand:
            self._skip(min(cand) - pos)
        else:
            # Keep the last 3 bytes: they may begin a token that the next read completes.
            self._skip(end - pos - min(3, end - pos - 1))

    def _feed_binary(self, out: list[bytes]) -> None:
        buf = self._buf
        start0, start1 = self._start[0], self._start[1]
        flen = self._frame_length
        while True:
            pos = self._pos
            avail = len(buf) - pos
            if avail < 2:
                return
            if buf[pos] == start0 and buf[pos + 1] == start1:
                try:
                    n = flen(buf, pos)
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
                if avail < n:
                    return  # wait for the rest (bounded: n <= max_buffer)
                out.append(bytes(buf[pos:pos + n]))
                self._pos = pos + n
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


__all__ = ["ADVANCED_TOKEN", "START_TOKENS", "Framer"]

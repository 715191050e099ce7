"""A preallocated ring of records addressed by sequence number.

Sequence numbers count every frame a stream ever committed (0, 1, 2, ...), independent of the
sender's frame numbers, so a reader's cursor is one integer and "how far behind" is a subtraction.
The ring holds the last ``capacity`` committed frames plus ``scratch`` free slots (at least one):
the decoder writes the next frames there before they are committed, so a packet that fails to
decode half way never corrupts a frame a reader may still fetch, and a batch of up to ``scratch``
frames can be decoded straight into place.
"""

from __future__ import annotations

import numpy as np


class FrameRing:
    """Frames ``[start, end)`` of a stream, at most ``capacity`` of them, in one numpy array."""

    __slots__ = ("buf", "capacity", "end", "scratch", "size", "slots", "start", "vbuf", "void")

    def __init__(self, capacity: int, dtype: np.dtype, *, scratch: int = 1) -> None:
        if capacity < 1:
            raise ValueError(f"ring capacity must be at least 1, got {capacity}")
        self.capacity = int(capacity)
        self.scratch = max(1, int(scratch))
        self.size = self.capacity + self.scratch
        self.buf = np.zeros(self.size, dtype=dtype)
        # np.zeros maps pages lazily: touch every page now, or the first pass through the ring
        # pays a page fault per frame on the hot path (measured: ~10x slower decoding)
        self.buf.view(np.uint8)[::4096] = 0
        # one 1-element view per slot, made once: decoders write into these without allocating
        self.slots = [self.buf[i : i + 1] for i in range(self.size)]
        # the same memory as opaque records: copying void records is one memcpy, while numpy
        # copies structured records field by field (measured 1.9 us vs 8.9 us for two records)
        self.void = np.dtype((np.void, self.buf.dtype.itemsize))
        self.vbuf = self.buf.view(self.void)
        self.start = 0  # oldest sequence number held
        self.end = 0  # next sequence number to be committed

    def __len__(self) -> int:
        return self.end - self.start

    @property
    def next_index(self) -> int:
        """Array index of the scratch slot the next frame goes into."""
        return self.end % self.size

    def commit(self) -> int:
        """Make the scratch slot the newest frame; returns the sequence number evicted, or -1."""
        self.end += 1
        if self.end - self.start > self.capacity:
            self.start += 1
            return self.start - 1
        return -1

    def advance(self, m: int) -> tuple[int, int]:
        """Commit ``m`` frames written (by the caller) into the next ``m`` slots at once.

        Returns the range of sequence numbers evicted ``(first, stop)``; their slots are still
        intact until the caller writes the new frames, so spill them first. ``m`` must not
        exceed ``scratch``.
        """
        old_start = self.start
        self.end += m
        self.start = max(self.start, self.end - self.capacity)
        return old_start, self.start

    def push(self, record: np.ndarray | np.void) -> int:
        """Copy one record in (spills, foreign decoders); a void record is copied as bytes."""
        if getattr(record, "dtype", None) == self.void:
            self.vbuf[self.end % self.size] = record
        else:
            self.buf[self.end % self.size] = record
        return self.commit()

    def reset_to(self, seq: int) -> None:
        """Empty the ring and continue numbering at ``seq`` (spills start where they are needed)."""
        self.start = self.end = seq

    def drop_until(self, seq: int) -> None:
        """Forget frames before ``seq`` (a reader consumed them)."""
        if seq > self.start:
            self.start = min(seq, self.end)

    def index_of(self, seq: int) -> int:
        return seq % self.size

    def views(self, start: int, stop: int) -> list[np.ndarray]:
        """Frames ``[start, stop)`` as one or two contiguous views (no copy). Must be held."""
        if start < self.start or stop > self.end or start > stop:
            raise IndexError(
                f"frames {start}..{stop} not held (ring holds {self.start}..{self.end})"
            )
        if start == stop:
            return []
        i, j = start % self.size, stop % self.size
        if i < j:
            return [self.buf[i:j]]
        if j == 0:
            return [self.buf[i:]]
        return [self.buf[i:], self.buf[:j]]

    def get(self, start: int, stop: int) -> np.ndarray:
        """A copy of frames ``[start, stop)``: safe to keep while the ring moves on."""
        self.views(start, stop)  # bounds check
        out = np.empty(stop - start, dtype=self.buf.dtype)
        self.copy_into(start, stop, out)
        return out

    def copy_into(self, start: int, stop: int, out: np.ndarray) -> None:
        """Copy frames ``[start, stop)`` into ``out`` (len stop - start). Not bounds-checked:
        the caller took the range from this ring in the same step."""
        size = self.size
        i = start % size
        n = stop - start
        if n <= 0:
            return
        vout = out.view(self.void)
        if i + n <= size:
            vout[:] = self.vbuf[i : i + n]
        else:
            first = size - i
            vout[:first] = self.vbuf[i:]
            vout[first:] = self.vbuf[: n - first]

    def last(self, n: int) -> np.ndarray:
        n = max(0, min(int(n), len(self)))
        return self.get(self.end - n, self.end)


__all__ = ["FrameRing"]

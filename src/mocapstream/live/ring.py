"""A preallocated ring of records addressed by sequence number.

Sequence numbers count every frame a stream ever committed (0, 1, 2, ...), independent of the
sender's frame numbers, so a reader's cursor is one integer and "how far behind" is a subtraction.
The ring holds the last ``capacity`` committed frames plus ``scratch`` free slots (at least one):
``write`` copies the next frames there before they are committed, so the frames they evict are
still intact to be spilled, and a batch of up to ``scratch`` frames is one copy.

Memory: a 4096-frame ring of records is about 20 MB. Creating a stream happens on the event
loop (a performer appears), so the ring costs nothing up front: the buffer is an anonymous
mapping without transparent huge pages, its pages are faulted in ``PREFAULT_AHEAD`` slots
ahead of the write position as frames are committed (one 256 KiB chunk, about 0.1 ms, per 54
frames). Measured on
the 2-core VM: touching the whole ring at creation took 8-10 ms with 4 KiB pages and 23-50 ms
when numpy's huge-page advice made the kernel compact memory on each fault, so ten avatars
appearing at once stalled the loop for 250-600 ms and overflowed the UDP socket buffer.
"""

from __future__ import annotations

import mmap

import numpy as np

#: Slots kept faulted in beyond the scratch slots, ahead of the next write.
PREFAULT_AHEAD = 64
#: Granularity of the prefault bookkeeping (bytes; a multiple of the page size).
_CHUNK = max(mmap.PAGESIZE, 1 << 18)
#: Linux >= 5.14: fault pages in writable without touching them (one syscall per chunk).
_MADV_POPULATE_WRITE = 23
_populate_write_works = hasattr(mmap.mmap, "madvise")


def _anonymous_zeros(count: int, dtype: np.dtype) -> tuple[np.ndarray, mmap.mmap | None]:
    """``np.zeros(count, dtype)`` in its own anonymous mapping, without transparent huge pages
    (numpy advises them for large arrays; with the kernel's default ``defrag=madvise`` a fault
    may then compact memory for milliseconds on the event loop)."""
    nbytes = count * dtype.itemsize
    size = max(mmap.PAGESIZE, -(-nbytes // mmap.PAGESIZE) * mmap.PAGESIZE)
    try:
        mm = mmap.mmap(-1, size)
    except (OSError, ValueError):  # no anonymous mappings here: numpy's own zeros
        return np.zeros(count, dtype=dtype), None
    nohuge = getattr(mmap, "MADV_NOHUGEPAGE", None)
    if nohuge is not None:
        try:
            mm.madvise(nohuge)
        except OSError:
            pass
    return np.frombuffer(mm, dtype=dtype, count=count), mm


class FrameRing:
    """Frames ``[start, end)`` of a stream, at most ``capacity`` of them, in one numpy array."""

    __slots__ = (
        "_chunks_left",
        "_faulted",
        "_map",
        "_reserved",
        "_touch_at",
        "buf",
        "capacity",
        "end",
        "scratch",
        "size",
        "stamps",
        "start",
        "vbuf",
        "void",
    )

    def __init__(self, capacity: int, dtype: np.dtype, *, scratch: int = 1) -> None:
        if capacity < 1:
            raise ValueError(f"ring capacity must be at least 1, got {capacity}")
        self.capacity = int(capacity)
        self.scratch = max(1, int(scratch))
        self.size = self.capacity + self.scratch
        self.buf, self._map = _anonymous_zeros(self.size, np.dtype(dtype))
        # Pages are mapped lazily. Untouched, the first pass through the ring would pay a page
        # fault per frame inside the decoder (measured: ~10x slower decoding); all at once here,
        # a new stream would stall the loop. So commits fault them in a little ahead.
        n_chunks = -(-self.buf.nbytes // _CHUNK)
        self._faulted = bytearray(n_chunks)
        self._chunks_left = n_chunks
        self._touch_at = 0  # the next commit at or past this sequence number prefaults
        # the same memory as opaque records: copying void records is one memcpy, while numpy
        # copies structured records field by field (measured 1.9 us vs 8.9 us for two records)
        self.void = np.dtype((np.void, self.buf.dtype.itemsize))
        self.vbuf = self.buf.view(self.void)
        #: receive stamps (``recv_mono_ns``) of every slot, read-only for readers
        names = self.buf.dtype.names or ()
        self.stamps = self.buf["recv_mono_ns"] if "recv_mono_ns" in names else None
        self.start = 0  # oldest sequence number held
        self.end = 0  # next sequence number to be committed
        self._reserved: np.ndarray | None = None  # scratch slots lent to a decoder

    def __len__(self) -> int:
        return self.end - self.start

    @property
    def next_index(self) -> int:
        """Array index of the scratch slot the next frame goes into."""
        return self.end % self.size

    def prefault(self) -> None:
        """Fault in the pages of the scratch slots and ``PREFAULT_AHEAD`` slots after them."""
        item = self.buf.itemsize
        nbytes = self.buf.nbytes
        lo = (self.end % self.size) * item
        hi = lo + (self.scratch + PREFAULT_AHEAD) * item
        self._fault_range(lo, min(hi, nbytes))
        if hi > nbytes:  # the window wraps to the start of the ring
            self._fault_range(0, min(hi - nbytes, nbytes))
        self._touch_at = (1 << 62) if self._chunks_left == 0 else self.end + PREFAULT_AHEAD // 2

    def _fault_range(self, lo: int, hi: int) -> None:
        global _populate_write_works
        flags = self._faulted
        for c in range(lo // _CHUNK, -(-hi // _CHUNK)):
            if flags[c]:
                continue
            a, b = c * _CHUNK, min((c + 1) * _CHUNK, self.buf.nbytes)
            if self._map is not None and _populate_write_works:
                try:  # non-destructive: the chunk may hold frames (after a wrap or reset)
                    self._map.madvise(_MADV_POPULATE_WRITE, a, -(-(b - a) // mmap.PAGESIZE)
                                      * mmap.PAGESIZE)
                except OSError:  # an older kernel: touch the pages instead
                    _populate_write_works = False
            if self._map is None or not _populate_write_works:
                # read-modify-write of one byte a page: faults it in and keeps its contents
                touch = self.buf.view(np.uint8)[a:b:mmap.PAGESIZE]
                np.bitwise_or(touch, 0, out=touch)
            flags[c] = 1
            self._chunks_left -= 1

    def commit(self) -> int:
        """Make the scratch slot the newest frame; returns the sequence number evicted, or -1."""
        self.end += 1
        if self.end >= self._touch_at:
            self.prefault()
        if self.end - self.start > self.capacity:
            self.start += 1
            return self.start - 1
        return -1

    def reserve(self, m: int) -> np.ndarray | None:
        """The next ``m`` scratch slots as one contiguous array of opaque records, for a decoder
        to fill in place; passing this array to ``write`` then commits it without a copy. None
        when the slots wrap around the end of the array (decode elsewhere; ``write`` copies).
        A reservation not written is simply dropped: the slots are scratch."""
        i = self.end % self.size
        if m > self.scratch or i + m > self.size:
            return None
        view = self._reserved = self.vbuf[i : i + m]
        return view

    def write(self, records: np.ndarray) -> tuple[int, int]:
        """Copy ``records`` (at most ``scratch`` of them, this ring's dtype or ``void``) into the
        slots after ``end`` and commit them: the only way a stream writes its ring.

        Returns the range of sequence numbers evicted ``(first, stop)``: the new frames went
        into the scratch slots, so the evicted slots are intact until the next write and a
        caller can spill them first.
        """
        m = len(records)
        if records is self._reserved:  # decoded in place into the reserved scratch slots
            self._reserved = None
        else:
            if m > self.scratch:
                raise ValueError(f"{m} records but only {self.scratch} scratch slots")
            if records.dtype.names is not None:  # structured: copied as opaque records
                records = records.view(self.void)
            size = self.size
            i = self.end % size
            j = i + m
            if j <= size:
                self.vbuf[i:j] = records
            else:  # the run wraps around the end of the array
                cut = size - i
                self.vbuf[i:] = records[:cut]
                self.vbuf[: m - cut] = records[cut:]
        old_start = self.start
        end = self.end = self.end + m
        if end >= self._touch_at:
            self.prefault()
        if end - old_start > self.capacity:
            self.start = end - self.capacity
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
        if self._chunks_left:
            self._touch_at = seq  # the write position moved: prefault around it next commit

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
        if stop > start:
            self.copy_void(start, stop, out.view(self.void))

    def copy_void(self, start: int, stop: int, vout: np.ndarray) -> None:
        """``copy_into`` for a destination already viewed as ``self.void`` records (a reader
        copying several ranges into one array makes that view once)."""
        size = self.size
        i = start % size
        n = stop - start
        if n <= 0:
            return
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

"""Batched decoding of full-body Calc PNS frames: the receiver's one Calc decode.

Why: decoding one frame per call costs about 5-10 us of numpy call overhead per frame, which
alone caps a receiver near 100k frames/s. Almost every live frame is the same shape (PNS, all 8
fields, 59 segments, 5,256 bytes), so the receiver checks the header with one
``struct.unpack_from``, leaves the datagram in a staging row, and decodes the whole receive
batch (one frame or 64) with one gather, one finiteness test and one Lost test.

Anything else (other masks, PNL, partial bodies, several frames per datagram) and every frame that
fails a vectorised check goes through ``calc.decode``, so errors keep the codec's exact kinds
and messages. The word map is built from the codec's public ``block_layout`` and
``FRAME_DTYPE``'s offsets; tests compare this path with ``calc.decode``. Sans-IO: bytes in,
records out.
"""

from __future__ import annotations

import struct

import numpy as np

from ..record import FLOAT_FIELDS, FRAME_DTYPE
from ..skeleton import N_SEGMENTS
from . import calc

HEADER = calc.HEADER_SIZE
BLOCK_WORDS = 22
PAYLOAD_BYTES = N_SEGMENTS * 4 * BLOCK_WORDS  # 5192
FRAME_BYTES = HEADER + PAYLOAD_BYTES  # 5256
FRAME_WORDS = FRAME_BYTES // 4
#: A stage row holds any datagram (the UDP transport receives straight into it).
ROW_BYTES = 65536

#: start u16 @0, major u8 @5, DataCount u32 @6, AvatarIndex u32 @10, FrameIndex u32 @46,
#: device u32 @50, mask u16 @54, end u16 @62
PEEK = struct.Struct("<H3xBII32xIIH6xH")
assert PEEK.size == HEADER

START, END = 0xDCCF, 0xECCF
LOST_ONE_F32 = 0x3F800000
LOST_NEG_ZERO_F32 = 0x80000000

FLOAT0 = FRAME_DTYPE.fields[FLOAT_FIELDS[0]][1] // 4  # first float word of a record
_REC_WORDS = FRAME_DTYPE.itemsize // 4


def _word_map() -> tuple[np.ndarray, int]:
    """For each record float word (in record order), its word in the payload; the Lost word."""
    layout = calc.block_layout(calc.DEVICE_PNS, calc.PNS_FULL_MASK)
    assert sum(w for _, _, w, _ in layout) == BLOCK_WORDS
    n_float = sum(np.prod(FRAME_DTYPE.fields[f][0].shape) for f in FLOAT_FIELDS)
    src = np.full(n_float, -1, dtype=np.intp)
    lost_col = -1
    seg = np.arange(N_SEGMENTS)[:, None]
    for name, word, words, _kind in layout:
        if name in FLOAT_FIELDS:
            base = FRAME_DTYPE.fields[name][1] // 4 - FLOAT0
            comp = np.arange(words)[None, :]
            src[(base + seg * words + comp).ravel()] = (seg * BLOCK_WORDS + word + comp).ravel()
        elif name == "lost":
            lost_col = word
    assert (src >= 0).all() and lost_col >= 0
    return src, lost_col


SRC, LOST_COL = _word_map()
N_FLOAT = len(SRC)


_DEVICE_PNS, _FULL_MASK = calc.DEVICE_PNS, calc.PNS_FULL_MASK


def is_full_pns(h: tuple, n: int) -> bool:
    """``h`` = ``PEEK.unpack_from(buf)``: a full-body PNS frame of exactly ``n`` bytes."""
    return (
        n == FRAME_BYTES
        and h[0] == START
        and h[7] == END
        and h[2] == PAYLOAD_BYTES
        and h[1] >= 2
        and h[5] == _DEVICE_PNS
        and h[6] == _FULL_MASK
    )


class CalcBatch:
    """Staged full PNS frames of one receive batch, decoded together by ``decode_rows``.

    A transport receives each datagram straight into ``rows[k]``; ``stage`` then tests its
    header and keeps it (the one full-PNS test on the hot path), ``add`` copies a frame that
    was read elsewhere (TCP).
    """

    def __init__(self, max_frames: int = 256) -> None:
        self.max_frames = max(1, int(max_frames))
        # One row per staged datagram, wide enough for any datagram, so the transport can
        # receive straight into the next row (no copy); only a frame's first 5 KiB are touched.
        self.stage = np.zeros((self.max_frames, ROW_BYTES), dtype=np.uint8)
        self.stage[:, :FRAME_BYTES] = 0  # fault the used pages in now, not on the hot path
        self.stage_mv = memoryview(self.stage).cast("B")
        self.rows = [self.stage_mv[j * ROW_BYTES : (j + 1) * ROW_BYTES] for j in
                     range(self.max_frames)]
        self.words = self.stage.view(np.uint32)  # (max, ROW_BYTES // 4)
        self.k = 0
        self.avatars: list[int] = []
        self.frames: list[int] = []
        self.mono: list[int] = []
        self.wall: list[int] = []

    def stage_received(self, h: tuple, recv_mono_ns: int, recv_wall_ns: int) -> bool:
        """The datagram just received into ``rows[k]``, whose header ``h`` is
        ``PEEK.unpack_from`` of it and whose length is ``FRAME_BYTES``: staged (True) when it
        is a full-body PNS frame, else False (nothing changes). ``is_full_pns`` in one call
        with the staging: this runs once per datagram."""
        if (
            h[0] == START
            and h[7] == END
            and h[2] == PAYLOAD_BYTES
            and h[1] >= 2
            and h[5] == _DEVICE_PNS
            and h[6] == _FULL_MASK
        ):
            self.avatars.append(h[3])
            self.frames.append(h[4])
            self.mono.append(recv_mono_ns)
            self.wall.append(recv_wall_ns)
            self.k += 1
            return True
        return False

    def add(self, buf, avatar: int, frame: int, recv_mono_ns: int, recv_wall_ns: int) -> bool:
        """Stage one frame (``buf[:FRAME_BYTES]``, copied unless ``buf`` is the next row);
        True when the stage is full."""
        k = self.k
        if buf is not self.rows[k]:
            self.stage_mv[k * ROW_BYTES : k * ROW_BYTES + FRAME_BYTES] = buf[:FRAME_BYTES]
        self.avatars.append(avatar)
        self.frames.append(frame)
        self.mono.append(recv_mono_ns)
        self.wall.append(recv_wall_ns)
        self.k = k + 1
        return self.k == self.max_frames

    def clear(self) -> None:
        self.k = 0
        self.avatars.clear()
        self.frames.clear()
        self.mono.clear()
        self.wall.clear()

    def payload(self) -> np.ndarray:
        """The staged frames' payloads as (k, 1298) u32 words (a view)."""
        return self.words[: self.k, HEADER // 4 : FRAME_WORDS]

    def frame_bytes(self, j: int) -> bytes:
        return bytes(self.stage_mv[j * ROW_BYTES : j * ROW_BYTES + FRAME_BYTES])


_ZEROS = np.zeros(N_FLOAT, dtype=np.float32)
_MAX = np.maximum.reduce
_ALL = np.logical_and.reduce
_ISFINITE = np.isfinite


def decode_rows(
    payload: np.ndarray,
    float_words: np.ndarray,
    lost: np.ndarray,
    *,
    allow_nonfinite: bool = False,
) -> np.ndarray | None:
    """Decode full PNS payloads (k, 1298 u32 words) into record slots, in place.

    ``float_words`` is the (k, N_FLOAT) u32 view of the slots' float run, ``lost`` their (k, 59)
    Lost bytes. Returns None when every frame is good, else a bool array marking the frames that
    failed (a non-finite float, a Lost word that is neither 0/1 nor 0.0/1.0): the slots then hold
    garbage for those rows and the caller redoes the good rows.
    """
    if not len(payload):
        return None
    payload.take(SRC, axis=1, out=float_words, mode="clip")
    words = payload[:, LOST_COL::BLOCK_WORDS]
    bad = None
    if _MAX(words, axis=None) <= 1:  # the ufunc itself: ndarray.max is a Python wrapper
        lost[...] = words
    else:
        ok = (words <= 1) | (words == LOST_ONE_F32) | (words == LOST_NEG_ZERO_F32)
        lost[...] = (words == 1) | (words == LOST_ONE_F32)
        if not ok.all():
            bad = ~ok.all(axis=1)
    if not allow_nonfinite:
        values = float_words.view(np.float32)
        if len(values) < 8:  # small batches: cheaper than entering np.errstate
            nonfinite = None
            if not _ALL(_ISFINITE(values), axis=None):
                nonfinite = ~np.isfinite(values).all(axis=1)
        else:
            # one pass, no temporaries: a NaN or inf anywhere in a row makes its dot product NaN
            with np.errstate(invalid="ignore"):  # inf * 0 is the expected signal here
                dots = values @ _ZEROS
            nonfinite = (dots != 0.0) if dots.any() else None  # NaN is truthy; 0.0 is not
        if nonfinite is not None:
            bad = nonfinite if bad is None else bad | nonfinite
    return bad


__all__ = ["FRAME_BYTES", "PEEK", "CalcBatch", "decode_rows", "is_full_pns"]

"""Vectorised number <-> text for the capture CSV: the writer's rows and their fixed-layout parse.

Why not ``np.savetxt`` / ``np.loadtxt``: they go through one C-level format or parse call per
value (3.3k and 11k rows/s for 1240 columns here). Here a whole batch is formatted or parsed with
a few dozen numpy passes.

The writer's float format is fixed-width scientific with 9 significant digits, e.g.
``-1.23456789e-05`` (sign always written). Nine digits make every float32 round-trip exactly:
the decimal differs from the float32 value by at most 5e-9 relative, far inside half a float32
ulp (3e-8 relative at least), so any correct parser gets the same float32 back, subnormals
included (their ulp is larger still). Zeros keep their sign (``-0.00000000e+00``); NaN and
infinities are written ``nan``, ``inf``, ``-inf``. Lost is ``0``/``1``, or empty for
``LOST_UNKNOWN``; Frame-No is a plain integer.

Because the float fields have a fixed width, a row of the writer's own output is a fixed byte
layout once its Frame-No width is known: :func:`parse_fixed` checks that layout against a byte
template and decodes digits with integer arithmetic. :class:`RowLayout` does the same for a row
shape with NaN / infinities / empty Lost fields learned from one line. Anything else goes to
the general parser.
"""

from __future__ import annotations

import itertools

import numpy as np

from ..record import FRAME_DTYPE, LOST_UNKNOWN
from ..skeleton import N_SEGMENTS
from .csv_columns import FIELD_SLICES

FLOATS = 20  # float components per segment
FLOAT_WIDTH = 16  # "-1.23456789e-05" + separator
SEGMENT_WIDTH = 2 + FLOATS * FLOAT_WIDTH  # "L," + 20 floats = 322 bytes
MAX_FRAME_DIGITS = 18  # int64-safe digit arithmetic
#: Rows per inner step: keeps the temporaries in cache (3-4x faster than whole batches here).
BLOCK_ROWS = 32

_EXP_OFF = 64  # decimal exponents handled: -64 .. 64 (float32 needs -45 .. 38)
_P10 = 10.0 ** np.arange(-_EXP_OFF, _EXP_OFF + 1, dtype=np.float64)


def _u32_table(rows: np.ndarray) -> np.ndarray:
    """(k, 4) ASCII bytes -> (k,) little-endian uint32 words."""
    return np.ascontiguousarray(rows.astype(np.uint8)).view("<u4").reshape(-1)


def _digit_tables() -> tuple[np.ndarray, ...]:
    i = np.arange(10000)
    lut4 = _u32_table(np.stack([i // 1000, i // 100 % 10, i // 10 % 10, i % 10], axis=1) + 48)
    i = np.arange(1000)
    e_col = np.full_like(i, ord("e"))
    lut3e = _u32_table(np.stack([i // 100 + 48, i // 10 % 10 + 48, i % 10 + 48, e_col], axis=1))
    # head word: sign, first digit, '.', second digit; index = 100 * negative + first two digits
    h = np.arange(200)
    sign = np.where(h >= 100, ord("-"), ord("+"))
    dd = h % 100
    head = _u32_table(np.stack([sign, dd // 10 + 48, np.full_like(h, ord(".")), dd % 10 + 48], 1))
    # exponent word: sign, two digits, separator; index = exponent + _EXP_OFF
    e = np.arange(-_EXP_OFF, _EXP_OFF + 1)
    ae = np.abs(e) % 100
    expw = _u32_table(
        np.stack(
            [np.where(e < 0, ord("-"), ord("+")), ae // 10 + 48, ae % 10 + 48, np.full_like(e, 44)],
            axis=1,
        )
    )
    return lut4, lut3e, head, expw


_LUT4, _LUT3E, _HEAD, _EXPW = _digit_tables()


def _words_of(text: str) -> np.ndarray:
    raw = np.frombuffer(text.ljust(FLOAT_WIDTH - 1).encode("ascii") + b",", dtype=np.uint8)
    return raw.view("<u4").copy()


# Non-finite values and zeros get whole fields from here (a zero's digits are all zeros).
_ZERO = (_words_of("+0.00000000e+00"), _words_of("-0.00000000e+00"))
#: Bytes of a 16-byte field to keep, by text length (0: a full-width number).
_KEEP = np.ones((5, FLOAT_WIDTH), dtype=bool)
for _n in (3, 4):
    _KEEP[_n, _n : FLOAT_WIDTH - 1] = False
_SPECIAL_TEXT = {"nan": _words_of("nan"), "inf": _words_of("inf"), "-inf": _words_of("-inf")}


def format_floats(x: np.ndarray, words: np.ndarray) -> dict[int, np.ndarray]:
    """float32 values -> their 16-byte fields (with trailing ',') in ``words`` (M, 4) uint32.

    Returns, for fields shorter than 15 characters (NaN, infinities), a map from text length
    to the flat indices of those fields, whose padding the caller must drop.
    """
    v = np.asarray(x, dtype=np.float32).reshape(-1).astype(np.float64)
    a = np.abs(v)
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.log10(a)
    np.floor(e, out=e)
    odd = ~np.isfinite(e)  # zero, NaN, +-inf
    any_odd = bool(odd.any())
    if any_odd:
        np.copyto(e, 0.0, where=odd)
        np.copyto(a, 1.0, where=odd)  # digits overwritten below; keeps the range check quiet
    ei = e.astype(np.intp)
    s = np.take(_P10, (8 + _EXP_OFF) - ei, mode="clip")
    s *= a
    np.rint(s, out=s)
    # floor(log10) can be off by one next to powers of ten: renormalise those few values
    off = s >= 1e9
    off |= s < 1e8
    if off.any():
        idx = np.flatnonzero(off)
        ei[idx] += np.where(s[idx] >= 1e9, 1, -1)
        s[idx] = np.rint(a[idx] * _P10[(8 + _EXP_OFF) - ei[idx]])
    m = s.astype(np.intp)
    tmp = np.empty(m.shape, dtype=np.uint32)
    q = m // 10_000_000
    q += np.signbit(v).view(np.uint8) * 100
    np.take(_HEAD, q, out=tmp, mode="clip")
    words[:, 0] = tmp
    q = m // 1000
    np.multiply(q, 1000, out=m)
    np.subtract(s.astype(np.intp), m, out=m)
    np.take(_LUT3E, m, out=tmp, mode="clip")
    words[:, 2] = tmp
    m = q // 10000
    m *= 10000
    q -= m
    np.take(_LUT4, q, out=tmp, mode="clip")
    words[:, 1] = tmp
    ei += _EXP_OFF
    np.take(_EXPW, ei, out=tmp, mode="clip")
    words[:, 3] = tmp
    short: dict[int, np.ndarray] = {}
    if any_odd:
        idx = np.flatnonzero(odd)
        vals = v[idx]
        zero = vals == 0
        if zero.any():
            z = idx[zero]
            neg = np.signbit(vals[zero])
            words[z[~neg]] = _ZERO[0]
            words[z[neg]] = _ZERO[1]
        nan = np.isnan(vals)
        pinf = vals == np.inf
        ninf = vals == -np.inf
        words[idx[nan]] = _SPECIAL_TEXT["nan"]
        words[idx[pinf]] = _SPECIAL_TEXT["inf"]
        words[idx[ninf]] = _SPECIAL_TEXT["-inf"]
        three = idx[nan | pinf]
        if three.size:
            short[3] = three
        if ninf.any():
            short[4] = idx[ninf]
    return short


def _frame_digits(frames: np.ndarray) -> np.ndarray:
    """Decimal digit count of non-negative integers (at least 1)."""
    n = np.ones(frames.shape, dtype=np.intp)
    p = 10
    while p <= (frames.max() if frames.size else 0):
        n += frames >= p
        p *= 10
    return n


def check_writable(frames: np.ndarray) -> None:
    """ValueError for records the CSV cannot hold so that the reader gives them back."""
    if frames.size == 0:
        return
    if int(frames["frame"].min()) < 0:
        i = int(np.argmin(frames["frame"]))
        raise ValueError(
            f"frame numbers must be >= 0 for the CSV; record {i} has {frames['frame'][i]}"
        )
    lost = frames["lost"]
    bad = (lost > 1) & (lost != LOST_UNKNOWN)
    if bad.any():
        r, s = np.argwhere(bad)[0]
        raise ValueError(
            f"Lost must be 0, 1 or LOST_UNKNOWN ({LOST_UNKNOWN}); record {r} segment {s} "
            f"has {lost[r, s]}"
        )


def format_rows(frames: np.ndarray) -> np.ndarray:
    """Whole CSV rows for a batch of FRAME_DTYPE records, as one uint8 array (ready to write)."""
    n = len(frames)
    if n == 0:
        return np.empty(0, dtype=np.uint8)
    check_writable(frames)
    digits = _frame_digits(frames["frame"])
    cuts = np.flatnonzero(digits[1:] != digits[:-1]) + 1
    if 0 < len(cuts) <= 8:  # Frame-No gains a digit: format each run at its own width
        bounds = [0, *cuts.tolist(), n]
        return np.concatenate(
            [_format_rows(frames[a:b], digits[a:b]) for a, b in itertools.pairwise(bounds)]
        )
    return _format_rows(frames, digits)


def _format_rows(frames: np.ndarray, digits: np.ndarray) -> np.ndarray:
    n = len(frames)
    fr = frames["frame"].astype(np.int64)
    wf = int(digits.max())
    width = wf + 1 + N_SEGMENTS * SEGMENT_WIDTH
    out = np.empty((n, width), dtype=np.uint8)
    rest = fr.copy()
    for j in range(wf - 1, -1, -1):
        out[:, j] = 48 + rest % 10
        rest //= 10
    out[:, wf] = 44
    seg = out[:, wf + 1 :].reshape(n, N_SEGMENTS, SEGMENT_WIDTH)
    lost = frames["lost"]
    np.add(lost, 48, out=seg[:, :, 0], casting="unsafe")
    seg[:, :, 1] = 44
    short: dict[int, list[np.ndarray]] = {}
    per_row = N_SEGMENTS * FLOATS
    floats = np.empty((BLOCK_ROWS, N_SEGMENTS, FLOATS), dtype=np.float32)
    words = np.empty((BLOCK_ROWS * per_row, 4), dtype=np.uint32)
    for i0 in range(0, n, BLOCK_ROWS):
        k = min(BLOCK_ROWS, n - i0)
        blk = frames[i0 : i0 + k]
        for name, first, count in FIELD_SLICES:
            floats[:k, :, first : first + count] = blk[name]
        w = words[: k * per_row]
        for length, idx in format_floats(floats[:k], w).items():
            short.setdefault(length, []).append(idx + i0 * per_row)
        seg[i0 : i0 + k, :, 2:] = w.view(np.uint8).reshape(k, N_SEGMENTS, FLOATS * FLOAT_WIDTH)
    out[:, -1] = 10
    unknown = lost == LOST_UNKNOWN
    ragged_frames = bool((digits != wf).any())
    if not (short or ragged_frames or unknown.any()):
        return out.reshape(-1)
    keep = np.ones((n, width), dtype=bool)
    if ragged_frames:
        keep[:, :wf] = np.arange(wf)[None, :] >= (wf - digits)[:, None]
    kseg = keep[:, wf + 1 :].reshape(n, N_SEGMENTS, SEGMENT_WIDTH)
    kseg[:, :, 0][unknown] = False
    if short:
        # drop each short field's padding: one flag per field, spread over its 16 bytes
        kinds = np.zeros(n * per_row, dtype=np.intp)
        for length, parts in short.items():
            kinds[np.concatenate(parts)] = length
        kfloat = kseg[:, :, 2:].reshape(n, N_SEGMENTS, FLOATS, FLOAT_WIDTH)
        kfloat[...] = _KEEP[kinds].reshape(kfloat.shape)
    return out[keep]


# ---- fixed-layout parse ---------------------------------------------------------------------

_TEMPLATES: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

_FIELD_LO = np.frombuffer(b"+0.00000000e+00,", dtype=np.uint8).copy()
_FIELD_HI = np.frombuffer(b"-9.99999999e-99,", dtype=np.uint8).copy()


def _template(wf: int, lost_width: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-byte (low, span) bounds, in ``byte - 48`` space, of a row with ``wf`` frame digits.

    ``lost_width`` 1: Lost is 0 or 1 in every segment; 0: Lost is empty (unknown) in all.
    """
    t = _TEMPLATES.get((wf, lost_width))
    if t is not None:
        return t
    sw = SEGMENT_WIDTH - 1 + lost_width
    lo = np.empty(wf + 1 + N_SEGMENTS * sw, dtype=np.uint8)
    hi = np.empty_like(lo)
    lo[:wf], hi[:wf] = ord("0"), ord("9")
    lo[wf] = hi[wf] = ord(",")
    seg_lo = lo[wf + 1 :].reshape(N_SEGMENTS, sw)
    seg_hi = hi[wf + 1 :].reshape(N_SEGMENTS, sw)
    if lost_width:
        seg_lo[:, 0], seg_hi[:, 0] = ord("0"), ord("1")
    seg_lo[:, lost_width] = seg_hi[:, lost_width] = ord(",")
    seg_lo[:, lost_width + 1 :] = np.tile(_FIELD_LO, FLOATS)
    seg_hi[:, lost_width + 1 :] = np.tile(_FIELD_HI, FLOATS)
    lo[-1] = hi[-1] = ord("\n")
    lo48 = (lo.astype(np.int16) - 48).astype(np.uint8)
    span = (hi.astype(np.int16) - lo.astype(np.int16)).astype(np.uint8)
    _TEMPLATES[(wf, lost_width)] = (lo48, span)
    return lo48, span


_COMMA48 = np.uint64((ord(",") - 48) % 256)
_U = np.uint64
_B = _U(0xFF)
_SWAR_M1 = _U(0x00FF00FF00FF00FF)
_SWAR_M2 = _U(0x0000FFFF0000FFFF)
_SWAR_M3 = _U(0x00000000FFFFFFFF)


def _decode_fields(f: np.ndarray, out: np.ndarray) -> bool:
    """(..., 16) fields in ``byte - 48`` space, template-checked -> float32 ``out`` (...).

    Works on each field as two little-endian uint64 words:
    w0 = sign d0 . d1 d2 d3 d4 d5,  w1 = d6 d7 d8 e esign e1 e0 ','.
    False when a sign byte is ',' (which the template's '+'..'-' range lets through) or a value
    is beyond float32: the general parser then names the problem.
    """
    w = f.view("<u8")
    w0 = np.ascontiguousarray(w[..., 0])
    w1 = np.ascontiguousarray(w[..., 1])
    sign = w0 & _B
    esign = (w1 >> _U(32)) & _B
    if (sign == _COMMA48).any() or (esign == _COMMA48).any():
        return False
    # the eight digits after the point, first digit in the lowest byte: combine pairwise
    x = w0 >> _U(24)
    x |= w1 << _U(40)
    x = (x * _U(10) + (x >> _U(8))) & _SWAR_M1
    x = (x * _U(100) + (x >> _U(16))) & _SWAR_M2
    x = (x * _U(10000) + (x >> _U(32))) & _SWAR_M3
    d0 = (w0 >> _U(8)) & _B
    d0 *= _U(100_000_000)
    x += d0
    mant = x.astype(np.float64)
    ex = ((w1 >> _U(40)) & _B).astype(np.intp)
    ex *= 10
    ex += ((w1 >> _U(48)) & _B).astype(np.intp)
    ex *= 252 - esign.astype(np.intp)  # '+' - 48 = 251 -> +1, '-' - 48 = 253 -> -1
    ex += _EXP_OFF - 8
    mant *= np.take(_P10, ex, mode="clip")
    mant *= 252.0 - sign.astype(np.float64)
    with np.errstate(over="ignore"):
        np.copyto(out, mant, casting="same_kind")
    return not np.isinf(out).any()


def _frame_width(chunk: bytes | memoryview) -> int:
    return bytes(chunk[: MAX_FRAME_DIGITS + 1]).find(b",")


def looks_fixed(chunk: bytes | memoryview) -> bool:
    """Whether the first line has a fixed layout's length (cheap pre-check)."""
    wf = _frame_width(chunk)
    if wf < 1:
        return False
    for sw in (SEGMENT_WIDTH, SEGMENT_WIDTH - 1):
        end = wf + N_SEGMENTS * sw
        if len(chunk) > end and chunk[end] == 10:
            return True
    return False


def parse_fixed(chunk: bytes | memoryview, n_lines: int) -> np.ndarray | None:
    """Records from ``n_lines`` whole rows in exactly the writer's layout, or None if not so.

    The rows must share one length and Frame-No width; every byte is checked against the
    layout's template, so a None here only means "use the general parser", never bad data
    accepted. Values are exact for text the writer wrote (see the module docstring).
    """
    if n_lines <= 0 or len(chunk) % n_lines:
        return None
    line_len = len(chunk) // n_lines
    wf = _frame_width(chunk)
    if wf < 1:
        return None
    lost_width = line_len - (wf + 1 + N_SEGMENTS * (SEGMENT_WIDTH - 1))
    if lost_width not in (0, N_SEGMENTS):
        return None
    lost_width //= N_SEGMENTS
    sw = SEGMENT_WIDTH - 1 + lost_width
    a = np.frombuffer(chunk, dtype=np.uint8).reshape(n_lines, line_len)
    lo48, span = _template(wf, lost_width)
    out = np.zeros(n_lines, dtype=FRAME_DTYPE)
    vals = np.empty((BLOCK_ROWS, N_SEGMENTS, FLOATS), dtype=np.float32)
    d = np.empty((BLOCK_ROWS, line_len), dtype=np.uint8)
    chk = np.empty_like(d)
    powers = 10 ** np.arange(wf - 1, -1, -1, dtype=np.int64)
    for i0 in range(0, n_lines, BLOCK_ROWS):
        k = min(BLOCK_ROWS, n_lines - i0)
        dk, ck, vk = d[:k], chk[:k], vals[:k]
        np.subtract(a[i0 : i0 + k], np.uint8(48), out=dk)
        np.subtract(dk, lo48, out=ck)
        if not (ck <= span).all():
            return None
        seg = dk[:, wf + 1 :].reshape(k, N_SEGMENTS, sw)
        f = seg[:, :, lost_width + 1 :].reshape(k, N_SEGMENTS, FLOATS, FLOAT_WIDTH)
        if not _decode_fields(f, vk):
            return None
        blk = out[i0 : i0 + k]
        blk["frame"] = dk[:, :wf].astype(np.int64) @ powers
        blk["lost"] = seg[:, :, 0] if lost_width else LOST_UNKNOWN
        for name, first, count in FIELD_SLICES:
            blk[name] = vk[:, :, first : first + count]
    return out


_SPECIAL_VALUES = {b"nan": np.nan, b"inf": np.inf, b"-inf": -np.inf}


class RowLayout:
    """The byte layout of one row of the writer's output that has NaN, infinities or empty
    Lost fields: learned from one line, then checked against every row of a chunk like
    :func:`parse_fixed`'s template. Captures from streams without Lost or without sensor data
    (BVH) repeat one such layout in every row.
    """

    def __init__(self, line: bytes) -> None:
        """``line`` with its newline; ValueError when it is not in the writer's style."""
        fields = line[:-1].split(b",")
        if len(fields) != 1 + N_SEGMENTS * (1 + FLOATS) or not line.endswith(b"\n"):
            raise ValueError("not a row of the writer's layout")
        length = len(line)
        lo = np.empty(length, dtype=np.uint8)
        hi = np.empty_like(lo)
        frame = fields[0]
        if not (frame.isdigit() and len(frame) <= MAX_FRAME_DIGITS):
            raise ValueError("Frame-No")
        self.frame_width = len(frame)
        lo[: len(frame)], hi[: len(frame)] = ord("0"), ord("9")
        regular: list[tuple[int, int, int]] = []
        special: list[tuple[int, int, float]] = []
        lost_pos = np.full(N_SEGMENTS, -1, dtype=np.intp)
        pos = len(frame)
        for j in range(1, len(fields)):
            lo[pos] = hi[pos] = ord(",")
            start = pos + 1
            f = fields[j]
            seg, k = divmod(j - 1, 1 + FLOATS)
            if k == 0:  # Lost
                if f in (b"0", b"1"):
                    lo[start], hi[start] = ord("0"), ord("1")
                    lost_pos[seg] = start
                elif f:
                    raise ValueError("Lost")
            elif len(f) == FLOAT_WIDTH - 1:
                lo[start : start + len(f)] = _FIELD_LO[:-1]
                hi[start : start + len(f)] = _FIELD_HI[:-1]
                regular.append((seg, k - 1, start))
            elif f in _SPECIAL_VALUES:
                lo[start : start + len(f)] = hi[start : start + len(f)] = np.frombuffer(f, np.uint8)
                special.append((seg, k - 1, _SPECIAL_VALUES[f]))
            else:
                raise ValueError("float field")
            pos = start + len(f)
        lo[pos] = hi[pos] = ord("\n")
        if pos != length - 1:
            raise ValueError("length")  # pragma: no cover
        self.length = length
        self.lo48 = (lo.astype(np.int16) - 48).astype(np.uint8)
        self.span = (hi.astype(np.int16) - lo.astype(np.int16)).astype(np.uint8)
        reg = np.array(regular, dtype=np.intp).reshape(-1, 3)
        self.reg_seg, self.reg_comp = reg[:, 0], reg[:, 1]
        self.reg_bytes = (reg[:, 2:3] + np.arange(FLOAT_WIDTH)).reshape(-1)
        spec = np.array(special, dtype=np.float64).reshape(-1, 3)
        self.spec_seg = spec[:, 0].astype(np.intp)
        self.spec_comp = spec[:, 1].astype(np.intp)
        self.spec_value = spec[:, 2].astype(np.float32)
        self.lost_known = np.flatnonzero(lost_pos >= 0)
        self.lost_pos = lost_pos[self.lost_known]

    def parse(self, chunk: bytes | memoryview, n_lines: int) -> np.ndarray | None:
        """Records from rows that all have exactly this layout, or None."""
        line_len = self.length
        if n_lines <= 0 or len(chunk) != n_lines * line_len:
            return None
        a = np.frombuffer(chunk, dtype=np.uint8).reshape(n_lines, line_len)
        wf = self.frame_width
        n_reg = len(self.reg_seg)
        out = np.zeros(n_lines, dtype=FRAME_DTYPE)
        vals = np.empty((BLOCK_ROWS, N_SEGMENTS, FLOATS), dtype=np.float32)
        dec = np.empty((BLOCK_ROWS, n_reg), dtype=np.float32)
        d = np.empty((BLOCK_ROWS, line_len), dtype=np.uint8)
        chk = np.empty_like(d)
        powers = 10 ** np.arange(wf - 1, -1, -1, dtype=np.int64)
        lost = np.full((BLOCK_ROWS, N_SEGMENTS), LOST_UNKNOWN, dtype=np.uint8)
        for i0 in range(0, n_lines, BLOCK_ROWS):
            k = min(BLOCK_ROWS, n_lines - i0)
            dk, ck, vk = d[:k], chk[:k], vals[:k]
            np.subtract(a[i0 : i0 + k], np.uint8(48), out=dk)
            np.subtract(dk, self.lo48, out=ck)
            if not (ck <= self.span).all():
                return None
            if n_reg:
                f = np.take(dk, self.reg_bytes, axis=1).reshape(k, n_reg, FLOAT_WIDTH)
                if not _decode_fields(f, dec[:k]):
                    return None
                vk[:, self.reg_seg, self.reg_comp] = dec[:k]
            vk[:, self.spec_seg, self.spec_comp] = self.spec_value
            blk = out[i0 : i0 + k]
            blk["frame"] = dk[:, :wf].astype(np.int64) @ powers
            lk = lost[:k]
            lk[:, self.lost_known] = dk[:, self.lost_pos]
            blk["lost"] = lk
            for name, first, count in FIELD_SLICES:
                blk[name] = vk[:, :, first : first + count]
        return out


__all__ = [
    "RowLayout",
    "check_writable",
    "format_floats",
    "format_rows",
    "looks_fixed",
    "parse_fixed",
]

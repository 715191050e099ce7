"""Captures out to BVH motion files, for animation tools (Blender, MotionBuilder, Maya...).

A record's global bone orientations and joint positions become, through Noitom's joint tree
(``Skeleton.bvh_parents``) and the same math as the live BVH conversion
(``codecs.bvh_convert.local_rotations`` / ``offsets_in_parents``), each joint's rotation in its
parent's frame (Euler degrees in ``rotation_order``, q = q_a1 * q_a2 * q_a3 as on the wire) and
its offset in its parent's frame (cm). The file is what Axis Studio / Axis Neuron export:

- HIERARCHY in wire (index) order, which is a depth-first walk of Noitom's tree, so a MOTION
  line holds the joints in the order of the BVH broadcast's payload. The ROOT's OFFSET is its
  rest position (0, height, 0) and its position channels carry the absolute Hips position (cm),
  as in Axis exports; leaves end in an End Site (``tpose.end_sites``).
- ``displacement=False``: Hips 6 channels, the other joints 3 (rotations): a reader places each
  joint by its OFFSET. ``displacement=True``: 6 channels on every joint, the per-frame offset
  measured from the record (what WithDisp = 1 broadcasts).
- OFFSETs (``offsets``): ``"median"`` (default) the per-joint median over the frames,
  ``"first"`` the first frame where the capture has the joint, ``"standard"`` the standard
  body's (``tpose.bone_offsets``), or an array (59, 3) in cm. A joint the capture never places
  (NaN positions: a recording of a WithDisp = 0 stream) takes the standard offset; the summary
  names such joints.
- ``Frame Time`` = 1 / rate; values with ``decimals`` (6, as Axis writes) fixed decimals.

NaN has no place in BVH: a joint whose rotation (or, with displacement, offset) is NaN in a
frame holds its last finite value (before any: 0 0 0, the rest pose; the standard offset); a
NaN Hips position likewise (before any: the standard Hips position). A position beyond what
the text carries (infinite, or beyond ``MAX_VALUE`` cm: garbage, not a pose) is held the same
way, and so is every value computed from it (the joint's and its children's offsets); such a
value is never an offset either. The counts are in the summary (``held_rotations`` /
``held_positions`` for NaN, ``held_out_of_range``): one bad value never stops an export.
Lost flags have no place either:
``lost_sidecar`` writes them next to the file (``<stem>.lost.csv``: ``Frame-No`` then one
column per segment, ``0`` / ``1``, empty for unknown, never 0), one row per MOTION line. BVH
has no frame numbers: a capture's frames are written in order, gaps are not filled (the
sidecar's Frame-No says which frame each line is).

Streaming, bounded memory, one pass for every ``offsets`` choice: the HIERARCHY comes first in
the file but its OFFSETs and the frame count are known only at the end, so the MOTION lines go
to a hidden spool file next to the output and the file is put together at ``close``. ``median``
keeps an evenly spaced sample of at most ``MEDIAN_SAMPLE`` frames per avatar (exact for shorter
takes). The output appears only when complete (``output_files.StagedOutputs``).
"""

from __future__ import annotations

import contextlib
import gzip
import os
import shutil
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .. import quat
from ..codecs.bvh_convert import local_rotations, offsets_in_parents
from ..errors import MocapstreamError
from ..framenumbers import OrderNumbers
from ..quat import check_order
from ..record import LOST_UNKNOWN, as_frames, by_avatar
from ..skeleton import AXIS_STUDIO, N_SEGMENTS, Skeleton
from ..skeleton import get as get_skeleton
from ..tpose import bone_offsets, end_sites, tpose_positions
from .kinds import is_compressed_name, split_name
from .output_files import StagedOutputs

#: The ``offsets`` choices by name.
OFFSET_CHOICES = ("median", "first", "standard")
#: Most frames per avatar whose offsets the median is taken over (an evenly spaced sample).
MEDIAN_SAMPLE = 16384
#: Largest magnitude written (cm or degrees): beyond it a value is not a pose but garbage.
MAX_VALUE = 1e9
#: Receive times kept per avatar to find the rate when none is given.
_RATE_SAMPLE = 1024
_SPOOL_BUFFER = 1 << 20
#: Records converted at a time (keeps the temporaries in cache).
_BLOCK = 256


class BvhValueError(MocapstreamError, ValueError):
    """A value the BVH text cannot carry (NaN, infinite, beyond ``MAX_VALUE``) given to
    ``format_fixed``; ``BvhWriter`` holds such values instead, so an export never sees it."""


# --- fixed-decimal text, vectorised ----------------------------------------------------------


def format_fixed(values: np.ndarray, decimals: int = 6) -> bytes:
    """Rows of finite values (N, C) as text lines, ``decimals`` fixed decimals, single spaces,
    ``\\n`` after each row; "-" only on a value that does not round to zero. A few numpy passes
    per digit for the whole batch (no per-float Python)."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2:
        raise ValueError("format_fixed needs a 2-d array")
    n, c = v.shape
    if n == 0 or c == 0:
        return b"\n" * n if c == 0 else b""
    bad = ~(np.abs(v) <= MAX_VALUE)  # NaN too
    if bad.any():
        r, k = np.argwhere(bad)[0]
        raise BvhValueError(f"value {v[r, k]} (row {r}, channel {k}) is not a finite value "
                            f"within {MAX_VALUE:g}")
    scale = 10**decimals
    m = np.rint(np.abs(v) * scale).astype(np.int64)
    neg = (v < 0) & (m > 0)
    ip, fp = np.divmod(m, scale)
    nd = np.ones(ip.shape, dtype=np.int64)
    p = 10
    top = int(ip.max())
    while p <= top:
        nd += ip >= p
        p *= 10
    w = int(nd.max())
    width = 1 + w + (1 + decimals if decimals else 0) + 1
    out = np.empty((n, c, width), dtype=np.uint8)
    out[..., 0] = 45  # "-"
    _digits(out, ip, 1, w)
    if decimals:
        out[..., w + 1] = 46  # "."
        _digits(out, fp, w + 2, decimals)
    out[..., -1] = 32
    out[:, -1, -1] = 10
    keep = np.ones((n, c, width), dtype=bool)
    keep[..., 0] = neg
    keep[..., 1 : w + 1] = np.arange(w) >= (w - nd)[..., None]
    return out[keep].tobytes()


def _digits(out: np.ndarray, value: np.ndarray, first: int, count: int) -> None:
    """``count`` decimal digits of ``value`` (zero-padded; below 2**31, which ``MAX_VALUE`` and
    at most 9 decimals ensure) into ``out[..., first:first+count]``; int32: faster divisions."""
    rest = value.astype(np.int32)
    q = np.empty_like(rest)
    r = np.empty_like(rest)
    for j in range(first + count - 1, first - 1, -1):
        np.divmod(rest, 10, out=(q, r))
        r += 48
        out[..., j] = r
        rest, q = q, rest


def _fmt(v: float, decimals: int) -> str:
    text = f"{v:.{decimals}f}"
    return text[1:] if text.startswith("-") and float(text) == 0 else text


# --- the standard body and the file's hierarchy -------------------------------------------


def standard_offsets(skeleton: Skeleton | str = AXIS_STUDIO) -> np.ndarray:
    """(59, 3) cm: the standard body's offsets along Noitom's tree; row 0 its Hips position."""
    skel = get_skeleton(skeleton)
    out = bone_offsets(skel, bvh=True) * 100.0
    out[0] = tpose_positions(skel)[0] * 100.0
    return out


def hierarchy_text(skeleton: Skeleton, offsets_cm: np.ndarray, rotation_order: str,
                   displacement: bool, decimals: int = 6) -> str:
    """The HIERARCHY section: joints in index order (a depth-first walk of Noitom's tree)."""
    parents = skeleton.bvh_parents
    children: dict[int, list[int]] = {i: [] for i in range(len(parents))}
    for i, p in enumerate(parents):
        if p >= 0:
            children[p].append(i)
    rot = " ".join(f"{a}rotation" for a in rotation_order)
    six = f"CHANNELS 6 Xposition Yposition Zposition {rot}"
    three = f"CHANNELS 3 {rot}"
    tips = {k: v * 100.0 for k, v in end_sites(skeleton).items()}
    lines = ["HIERARCHY"]

    def vec(v: np.ndarray) -> str:
        return " ".join(_fmt(float(x), decimals) for x in v)

    def emit(i: int, depth: int) -> None:
        pad = "    " * depth
        lines.append(f"{pad}{'ROOT' if i == 0 else 'JOINT'} {skeleton.names[i]}")
        lines.append(pad + "{")
        lines.append(f"{pad}    OFFSET {vec(offsets_cm[i])}")
        lines.append(f"{pad}    {six if (i == 0 or displacement) else three}")
        for ch in children[i]:
            emit(ch, depth + 1)
        if not children[i]:
            tip = tips.get(i, np.zeros(3))
            lines.extend([f"{pad}    End Site", f"{pad}    {{",
                          f"{pad}        OFFSET {vec(tip)}", f"{pad}    }}"])
        lines.append(pad + "}")

    emit(0, 0)
    return "\n".join(lines) + "\n"


def _ffill(values: np.ndarray, ok: np.ndarray, last: np.ndarray) -> np.ndarray:
    """``values`` (N, J, k) with the rows where ``ok`` (N, J) is False replaced by the last good
    row of the same joint, ``last`` (J, k) before the batch's first."""
    if ok.all():
        return values
    n = len(values)
    ext = np.concatenate((last[None], values), axis=0)
    idx = np.where(np.concatenate((np.ones((1, ok.shape[1]), bool), ok)),
                   np.arange(n + 1)[:, None], 0)
    np.maximum.accumulate(idx, axis=0, out=idx)
    return np.take_along_axis(ext, idx[..., None], axis=0)[1:]


class BvhWriter:
    """One avatar's BVH motion file (see the module's docstring). ``write`` takes FRAME_DTYPE
    batches of that avatar; ``close`` writes ``path`` whole (header, then the spooled MOTION).
    ``lost_sidecar``: a path for the Lost flags (written as the frames come). The caller makes
    the write atomic (``BvhSink`` stages every file)."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        skeleton: Skeleton | str = AXIS_STUDIO,
        rotation_order: str = "YXZ",
        displacement: bool = False,
        offsets: str | np.ndarray = "median",
        rate_hz: float | None = None,
        overwrite: bool = False,
        decimals: int = 6,
        compresslevel: int = 6,
        lost_sidecar: str | os.PathLike[str] | None = None,
    ) -> None:
        self.path = Path(path)
        self.skeleton = get_skeleton(skeleton)
        self.order = check_order(rotation_order)
        self.displacement = bool(displacement)
        if not 0 <= int(decimals) <= 9:
            raise ValueError(f"decimals must be 0 to 9, not {decimals}")
        self.decimals = int(decimals)
        self.compresslevel = compresslevel
        self.overwrite = overwrite
        if rate_hz is not None and not (rate_hz > 0 and np.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be positive, not {rate_hz}")
        self.rate_hz = rate_hz
        self._standard = standard_offsets(self.skeleton)
        if isinstance(offsets, str):
            if offsets not in OFFSET_CHOICES:
                raise ValueError(f"offsets must be one of {', '.join(OFFSET_CHOICES)} or an "
                                 f"array (59, 3) cm, not {offsets!r}")
            self.offsets_mode, self._given = offsets, None
        else:
            given = np.asarray(offsets, dtype=np.float64)
            if given.shape != (N_SEGMENTS, 3) or not np.isfinite(given).all():
                raise ValueError("offsets as an array must be (59, 3) finite values in cm")
            self.offsets_mode, self._given = "array", given
        if self.path.exists() and not overwrite:
            raise FileExistsError(f"{self.path} exists (pass --overwrite to replace it)")
        self._parents = self.skeleton.parent_array(bvh=True)
        self.frames_written = 0
        self.held_rotations = 0
        self.held_positions = 0
        self.held_out_of_range = 0
        # the last value written per joint: held over NaN
        self._last_euler = np.zeros((N_SEGMENTS, 3))
        self._last_trans = self._standard.copy()  # row 0: the Hips position
        # offsets: first found per joint, or the median's sample
        self._first = np.full((N_SEGMENTS, 3), np.nan)
        self._sample: list[np.ndarray] = []
        self._sampled = 0
        self._stride = 1
        self._seen = 0
        self._rate_rows: list[np.ndarray] = []
        self._rate_kept = 0
        # the sidecar first: an existing one is refused before a spool exists to be left behind
        self._sidecar: Any = None
        self.sidecar_path = None if lost_sidecar is None else Path(lost_sidecar)
        if self.sidecar_path is not None:
            self._sidecar = open(self.sidecar_path, "w" if overwrite else "x",
                                 encoding="ascii", newline="\n", buffering=_SPOOL_BUFFER)
        stem, _ = split_name(self.path)
        try:
            fd, spool = tempfile.mkstemp(dir=self.path.parent, prefix=f".{stem}.",
                                         suffix=".spool")
        except BaseException:
            if self._sidecar is not None:  # the sidecar just made goes too
                self._sidecar.close()
                with contextlib.suppress(OSError):
                    os.unlink(self.sidecar_path)  # type: ignore[arg-type]
            raise
        self._spool_path = Path(spool)
        self._spool = os.fdopen(fd, "wb", buffering=_SPOOL_BUFFER)
        if self._sidecar is not None:
            self._sidecar.write("Frame-No," + ",".join(self.skeleton.names) + "\n")
        self._closed = False

    # -- per batch -----------------------------------------------------------------------------
    def write(self, frames: np.ndarray) -> None:
        """Append one avatar's records (FRAME_DTYPE) as MOTION lines."""
        if self._closed:
            raise ValueError("write to a closed BvhWriter")
        batch = as_frames(frames)
        for i in range(0, len(batch), _BLOCK):  # blocks: the temporaries stay in cache
            self._write_block(batch[i : i + _BLOCK])

    def _write_block(self, batch: np.ndarray) -> None:
        n = len(batch)
        if n == 0:
            return
        parents = self._parents
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            g = quat.normalize(batch["bone_quat"].astype(np.float64))
            p = batch["joint_posi"].astype(np.float64) * 100.0  # cm
            # a position the text cannot carry is not a pose: NaN from here on (held, never an
            # offset), and so are the offsets computed from it; counted apart from NaN
            far_p = (np.abs(p) > MAX_VALUE).any(axis=2)
            p[far_p] = np.nan
            local, gpc = local_rotations(g, parents)
            euler = quat.to_euler(local, self.order)
            # the offsets of every frame only where they are written or still looked for; the
            # median's sample needs its own frames only
            every = self.displacement or (self.offsets_mode == "first"
                                          and np.isnan(self._first[:, 0]).any())
            off = None
            if every:
                off = np.empty_like(p)
                off[:, 0] = p[:, 0]
                off[:, 1:] = offsets_in_parents(gpc, p, parents)
            # the joints whose written translation comes from a position out of range: its own
            # (or, for an offset, its parent's too)
            far_off = far_p.copy()
            far_off[:, 1:] |= far_p[:, parents[1:]]
            if off is not None:
                far_off |= (np.abs(off) > MAX_VALUE).any(axis=2)
            if self.offsets_mode == "median":
                pick = slice((-self._seen) % self._stride, None, self._stride)
                if off is not None:
                    picked = off[pick].copy()
                else:
                    picked = np.empty_like(p[pick])
                    picked[:, 0] = p[pick, 0]
                    picked[:, 1:] = offsets_in_parents(gpc[pick], p[pick], parents)
                picked[(np.abs(picked) > MAX_VALUE).any(axis=2)] = np.nan
                self._add_to_sample(picked, n)
        ok_rot = np.isfinite(euler).all(axis=2)
        ok_off = None if off is None else np.isfinite(off).all(axis=2) & ~far_off
        if self.offsets_mode == "first" and ok_off is not None:
            self._first_offsets(off, ok_off)
        self._collect_rate(batch)
        self.held_rotations += int(ok_rot.size - np.count_nonzero(ok_rot))
        euler = _ffill(euler, ok_rot, self._last_euler)
        self._last_euler = euler[-1].copy()
        if self.displacement:
            assert off is not None and ok_off is not None
            self._count_held(ok_off, far_off)
            trans = _ffill(off, ok_off, self._last_trans)
            self._last_trans = trans[-1].copy()
            values = np.concatenate((trans, euler), axis=2).reshape(n, -1)
        else:
            ok_hips = np.isfinite(p[:, :1]).all(axis=2)
            self._count_held(ok_hips, far_p[:, :1])
            hips = _ffill(p[:, :1], ok_hips, self._last_trans[:1])
            self._last_trans[0] = hips[-1, 0]
            values = np.concatenate((hips[:, 0], euler.reshape(n, -1)), axis=1)
        self._spool.write(format_fixed(values, self.decimals))
        if self._sidecar is not None:
            self._write_lost(batch)
        self.frames_written += n

    def _count_held(self, ok: np.ndarray, far: np.ndarray) -> None:
        """Translations held: out of range (``far``), else NaN."""
        far_held = int(np.count_nonzero(far & ~ok))
        self.held_out_of_range += far_held
        self.held_positions += int(ok.size - np.count_nonzero(ok)) - far_held

    def _first_offsets(self, off: np.ndarray, ok: np.ndarray) -> None:
        missing = np.isnan(self._first[:, 0])
        for j in np.flatnonzero(missing & ok.any(axis=0)):
            self._first[j] = off[int(np.argmax(ok[:, j])), j]

    def _add_to_sample(self, picked: np.ndarray, n: int) -> None:
        """The median's sample: every ``stride``-th frame; a full sample drops every other one
        and doubles the stride."""
        self._seen += n
        if len(picked):
            self._sample.append(picked.astype(np.float32))
            self._sampled += len(picked)
        while self._sampled > MEDIAN_SAMPLE:
            # the sample holds frames 0, s, 2s, ...: every other one is 0, 2s, 4s, ...
            whole = np.concatenate(self._sample)[::2]
            self._sample, self._sampled = [whole], len(whole)
            self._stride *= 2

    def _collect_rate(self, batch: np.ndarray) -> None:
        if self.rate_hz is None and self._rate_kept < _RATE_SAMPLE:
            part = batch[: _RATE_SAMPLE - self._rate_kept][["frame", "recv_mono_ns",
                                                           "recv_wall_ns"]]
            self._rate_rows.append(part.copy())
            self._rate_kept += len(part)

    def _write_lost(self, batch: np.ndarray) -> None:
        lost = batch["lost"]
        n = len(batch)
        cells = np.empty((n, N_SEGMENTS, 2), dtype=np.uint8)
        cells[..., 0] = 48 + np.minimum(lost, 1)
        cells[..., 1] = 44
        cells[:, -1, 1] = 10
        keep = np.ones(cells.shape, dtype=bool)
        keep[..., 0] = (lost == 0) | (lost == 1)  # anything else (LOST_UNKNOWN): empty
        body = cells.reshape(n, -1)
        kept = keep.reshape(n, -1)
        frames = batch["frame"].tolist()
        self._sidecar.write("".join(
            f"{f}," + body[i][kept[i]].tobytes().decode("ascii") for i, f in enumerate(frames)
        ))

    # -- the end -------------------------------------------------------------------------------
    def offsets_cm(self) -> tuple[np.ndarray, list[int]]:
        """The OFFSETs the file gets (59, 3) cm (row 0 the ROOT's, (0, height, 0)), and the
        joints that fell back to the standard body's."""
        std = self._standard
        if self.offsets_mode == "array":
            return self._given.copy(), []
        if self.offsets_mode == "standard":
            out = std.copy()
        elif self.offsets_mode == "first":
            out = self._first.copy()
        else:
            if self._sample:
                whole = np.concatenate(self._sample).astype(np.float64)
                with np.errstate(invalid="ignore"), warnings_quiet():
                    out = np.nanmedian(whole, axis=0)
            else:
                out = np.full((N_SEGMENTS, 3), np.nan)
        fallback = [int(j) for j in np.flatnonzero(~np.isfinite(out).all(axis=1))]
        out[fallback] = std[fallback]
        out[0] = (0.0, out[0, 1], 0.0)  # the root: its rest height only
        return out, fallback

    def rate(self) -> tuple[float, str]:
        """The rate written (Frame Time = 1 / rate) and where it came from."""
        if self.rate_hz is not None:
            return float(self.rate_hz), "given"
        if self._rate_rows:
            from ..record import FRAME_DTYPE
            from .rate import infer_rate

            rows = np.concatenate(self._rate_rows)
            sample = np.zeros(len(rows), FRAME_DTYPE)
            for name in ("frame", "recv_mono_ns", "recv_wall_ns"):
                sample[name] = rows[name]
            rate = infer_rate(sample)
            if rate:
                return rate, "recv times"
        return 60.0, "default"

    def close(self) -> dict[str, Any]:
        """Write the file (header, then the MOTION lines); returns what was written."""
        if self._closed:
            return self._summary
        self._closed = True
        try:
            self._spool.close()
            if self._sidecar is not None:
                self._sidecar.close()
            offsets, fallback = self.offsets_cm()
            rate, origin = self.rate()
            head = hierarchy_text(self.skeleton, offsets, self.order, self.displacement,
                                  self.decimals)
            head += f"MOTION\nFrames: {self.frames_written}\nFrame Time: {1.0 / rate!r}\n"
            with open(self.path, "wb" if self.overwrite else "xb") as raw, \
                    open(self._spool_path, "rb") as spool:
                out: Any = raw
                if is_compressed_name(self.path):  # the name asks for gzip (kinds table)
                    out = gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0,
                                        compresslevel=self.compresslevel)
                with out if out is not raw else contextlib.nullcontext():
                    out.write(head.encode("ascii"))
                    shutil.copyfileobj(spool, out, _SPOOL_BUFFER)
        finally:
            self.discard_spool()
        self._summary = {
            "path": str(self.path), "frames": self.frames_written, "rate_hz": rate,
            "rate_origin": origin, "frame_time_s": 1.0 / rate, "offsets": self.offsets_mode,
            "offsets_from_standard": [self.skeleton.names[j] for j in fallback],
            "held_rotations": self.held_rotations, "held_positions": self.held_positions,
            "held_out_of_range": self.held_out_of_range,
            "lost_sidecar": None if self.sidecar_path is None else str(self.sidecar_path),
        }
        return self._summary

    def discard_spool(self) -> None:
        """Remove the spool (after close, or when the file is abandoned)."""
        with contextlib.suppress(OSError):
            self._spool.close()
        if self._sidecar is not None:
            with contextlib.suppress(OSError):
                self._sidecar.close()
        with contextlib.suppress(OSError):
            os.unlink(self._spool_path)

    def abort(self) -> None:
        """Give up: the spool goes, nothing is written to ``path``."""
        self._closed = True
        self._summary = {}
        self.discard_spool()


@contextlib.contextmanager
def warnings_quiet():
    """numpy's "All-NaN slice" RuntimeWarning is expected: such joints fall back."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def sidecar_path(bvh_path: str | os.PathLike[str]) -> Path:
    """Where the Lost flags of ``bvh_path`` go: ``take.bvh`` -> ``take.lost.csv``."""
    stem, _ = split_name(bvh_path)
    return Path(bvh_path).with_name(f"{stem}.lost.csv")


def read_lost_sidecar(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """A Lost sidecar back: frame numbers (N,), Lost (N, 59) uint8 with ``LOST_UNKNOWN`` for an
    empty field, and the segment names of its header."""
    with open(path, encoding="ascii") as f:
        header = f.readline().rstrip("\n").split(",")
        if header[0] != "Frame-No":
            raise ValueError(f"{path}: not a Lost sidecar (its header starts {header[0]!r})")
        rows = [line.rstrip("\n").split(",") for line in f if line.strip()]
    frames = np.array([int(r[0]) for r in rows], dtype=np.int64)
    lost = np.array([[LOST_UNKNOWN if c == "" else int(c) for c in r[1:]] for r in rows],
                    dtype=np.uint8).reshape(len(rows), len(header) - 1)
    return frames, lost, header[1:]


class BvhSink:
    """BVH output behind the sink interface (what ``create_capture("x.bvh")`` returns): one
    file per avatar, as the CSV sink does (the first avatar seen, or ``main_avatar``, writes
    the path; avatar k writes ``<stem>.avatar<k><ext>``), each with its Lost sidecar when
    ``lost_sidecar``. Every file is staged and appears only when complete: on ``staging``'s
    commit when given (``convert``), else at ``close``. ``rate_hz`` None: from the frames'
    receive times, else 60 (the summary says which). The other options are ``BvhWriter``'s."""

    def __init__(
        self,
        out: str | os.PathLike[str],
        *,
        overwrite: bool = False,
        skeleton: Any = None,
        staging: StagedOutputs | None = None,
        main_avatar: int | None = None,
        rotation_order: str = "YXZ",
        displacement: bool = False,
        offsets: str | np.ndarray = "median",
        rate_hz: float | None = None,
        lost_sidecar: bool = False,
        decimals: int = 6,
        compresslevel: int = 6,
    ) -> None:
        self.out = Path(out)
        if self.out.exists() and not overwrite:
            raise FileExistsError(f"{self.out} exists (pass --overwrite to replace it)")
        self.main_avatar = main_avatar
        self._own_staging = staging is None
        self.staging = StagedOutputs(overwrite=overwrite) if staging is None else staging
        self._options = dict(skeleton=get_skeleton(skeleton or AXIS_STUDIO),
                             rotation_order=check_order(rotation_order),
                             displacement=displacement, offsets=offsets, rate_hz=rate_hz,
                             decimals=decimals, compresslevel=compresslevel)
        if isinstance(offsets, str) and offsets not in OFFSET_CHOICES:
            raise ValueError(f"offsets must be one of {', '.join(OFFSET_CHOICES)}, "
                             f"not {offsets!r}")
        self.lost_sidecar = lost_sidecar
        self._writers: dict[int, BvhWriter] = {}
        self._paths: dict[int, Path] = {}
        self._order = OrderNumbers()
        self._summaries: dict[int, dict[str, Any]] = {}
        self._closed = False

    def _writer(self, avatar: int) -> BvhWriter:
        from .sinks import avatar_path

        if self.main_avatar is None:
            self.main_avatar = avatar
        path = self.out if avatar == self.main_avatar else avatar_path(self.out, avatar)
        work = self.staging.stage(path)
        side = None
        if self.lost_sidecar:
            side = self.staging.stage(sidecar_path(path))
        w = BvhWriter(work, overwrite=True, lost_sidecar=side, **self._options)
        self._paths[avatar] = path
        self._writers[avatar] = w
        return w

    def write(self, frames: np.ndarray) -> None:
        batch = as_frames(frames)
        if not len(batch):
            return
        for a, part in by_avatar(self._order.fill(batch)):
            (self._writers.get(a) or self._writer(a)).write(part)

    def flush(self) -> None:
        """Nothing to hand over early: a BVH file is written whole at ``close``."""

    def close(self, summary: Mapping[str, Any] | None = None) -> None:
        """Write every avatar's file; without an outside ``staging``, move them into place.
        A ``summary`` whose ``stop_reason`` is ``failed`` abandons the files instead."""
        if self._closed:
            return
        self._closed = True
        failed = summary is not None and summary.get("stop_reason") == "failed"
        try:
            for a, w in self._writers.items():
                if failed:
                    w.abort()
                else:
                    self._summaries[a] = w.close()
        except BaseException:
            for w in self._writers.values():
                w.abort()
            if self._own_staging:
                self.staging.abort()
            raise
        if self._own_staging:
            if failed:
                self.staging.abort()
            else:
                self.staging.commit()

    def __enter__(self) -> BvhSink:
        return self

    def __exit__(self, exc_type: Any, *exc: object) -> None:
        if exc_type is not None:
            self.close({"stop_reason": "failed"})
        else:
            self.close()

    def files(self) -> dict[int, str]:
        return {a: str(p) for a, p in self._paths.items()}

    def sidecars(self) -> dict[int, str]:
        """Avatar -> its Lost sidecar (with ``lost_sidecar``)."""
        return {a: str(sidecar_path(p)) for a, p in self._paths.items()} \
            if self.lost_sidecar else {}

    def outputs(self) -> list[dict]:
        return [{"path": str(self._paths[a]), "frames": w.frames_written}
                for a, w in self._writers.items()]

    def size(self) -> int:
        return sum(w._spool.tell() if not w._closed else 0 for w in self._writers.values())

    def summary(self) -> dict[str, Any]:
        """Per avatar (as a string): file, frames, rate, offsets, held values, sidecar."""
        out = {}
        for a, s in self._summaries.items():
            out[str(a)] = {**s, "path": str(self._paths[a]),
                           "lost_sidecar": self.sidecars().get(a)}
        return out


def write_bvh(
    path: str | os.PathLike[str],
    frames: np.ndarray | Iterable[np.ndarray],
    *,
    skeleton: Skeleton | str = AXIS_STUDIO,
    rotation_order: str = "YXZ",
    displacement: bool = False,
    offsets: str | np.ndarray = "median",
    rate_hz: float | None = None,
    overwrite: bool = False,
    lost_sidecar: bool = False,
    decimals: int = 6,
) -> dict[str, Any]:
    """Write records (one FRAME_DTYPE array, or an iterable of batches) as BVH motion files,
    one per avatar (avatar k after the first: ``<stem>.avatar<k><ext>``); see the module's
    docstring for the choices. Returns ``frames``, ``files`` (avatar -> path) and, per avatar,
    ``per_avatar`` (rate and its origin, offsets, the joints on standard offsets, held values,
    the Lost sidecar). Nothing appears under a final name unless every file is complete."""
    batches: Iterable[np.ndarray]
    batches = (frames,) if isinstance(frames, np.ndarray | np.void) else frames
    sink = BvhSink(path, overwrite=overwrite, skeleton=skeleton, rotation_order=rotation_order,
                   displacement=displacement, offsets=offsets, rate_hz=rate_hz,
                   lost_sidecar=lost_sidecar, decimals=decimals)
    n = 0
    with sink:
        for batch in batches:
            sink.write(batch)
            n += len(batch)
    return {"frames": n, "files": {str(a): p for a, p in sink.files().items()},
            "per_avatar": sink.summary()}


__all__ = ["MEDIAN_SAMPLE", "OFFSET_CHOICES", "BvhSink", "BvhWriter", "format_fixed",
           "hierarchy_text", "read_lost_sidecar", "sidecar_path", "standard_offsets",
           "write_bvh"]

"""``open_capture`` and ``create_capture``: one way to read and write every kind of capture.

    with mocapstream.open_capture("take.mcap", avatar=1) as cap:
        cap.rate_hz, cap.avatars, cap.metadata["skeleton"]
        for batch in cap.frames(batch_size=4096):   # FRAME_DTYPE arrays
            ...
    with mocapstream.create_capture("out.csv.gz", overwrite=True) as sink:
        sink.write(batch)

The kind comes from the table in ``capture.kinds`` (by name; by content when the name says
nothing); the options go to that kind's reader or writer (``capture.readers``,
``capture.sinks``), and one the kind does not take is refused by name.
"""

from __future__ import annotations

import os
from typing import Any

from .kinds import KINDS, CaptureError, CaptureKind, capture_kind


def _kind(path: str | os.PathLike[str], kind: str | None, *, write: bool) -> CaptureKind:
    if kind is not None:
        try:
            return KINDS[kind]
        except KeyError:
            raise CaptureError(f"unknown kind of capture {kind!r} (expected "
                               f"{', '.join(KINDS)})") from None
    if write:
        return capture_kind(path, writable=True)
    try:
        return capture_kind(path)
    except CaptureError:
        try:  # a name that says nothing: the content may (a renamed take)
            return capture_kind(path, sniff=True)
        except (CaptureError, OSError):
            pass
        raise


def open_capture(path: str | os.PathLike[str], *, kind: str | None = None,
                 **options: Any) -> Any:
    """A reader of the capture at ``path``: CSV (``.csv``, ``.csv.gz``), MCAP, Parquet or BVH
    (``.bvh``, ``.bvh.gz``), by its name, else its content (``kind`` forces one).

    The reader has ``frames(batch_size=1024)`` (an iterator of FRAME_DTYPE arrays, a new pass
    each call), ``poses(batch_size=...)`` for BVH (POSE_DTYPE arrays, as a BVH stream sends
    them), ``rate_hz`` / ``rate_origin``, ``avatars``, ``metadata`` (``format``, ``skeleton``,
    and what the file states), ``count()``, ``close()``; it is a context manager.

    Options (None means the default): ``avatar`` (every kind: MCAP reads only that avatar,
    CSV and BVH records get it), ``strict`` (CSV: a cut last row raises; MCAP: a file not
    closed raises), ``skip_damaged`` (MCAP), ``skeleton`` (CSV: the header must name it; BVH:
    the file must state it), ``rotation_order`` and ``avatar_name`` (BVH), ``check_count``
    (CSV). A missing file or an unknown kind raises ``CaptureError``; the kind's own reader
    raises its format errors (``CsvFormatError``, ``McapFormatError``, ``BvhFormatError``).
    """
    k = _kind(path, kind, write=False)
    return k.open(path, **k.check_options(path, options))


def create_capture(path: str | os.PathLike[str], *, kind: str | None = None,
                   **options: Any) -> Any:
    """A sink writing the capture at ``path``: CSV (``.csv``; ``.csv.gz`` compressed), MCAP or
    Parquet (docs/DATAFRAME.md: one file per avatar, written whole) or BVH (``.bvh``,
    ``.bvh.gz``: ``capture.bvh_writer.BvhSink``), by its name (``kind`` forces one).

    The sink has ``write(batch)`` (FRAME_DTYPE, any avatars), ``flush()``,
    ``close(summary=None)``, ``files()`` (avatar -> file), ``outputs()``; it is a context
    manager. A CSV or BVH file holds one avatar: the others go to ``<stem>.avatar<k><ext>``
    next to it; a BVH file appears only when complete (at ``close``).

    Options (None means the default): ``overwrite`` (an existing file is refused without it),
    ``skeleton`` (CSV: the header's names; MCAP: stated in the session), ``staging``
    (``StagedOutputs``: files appear only on its ``commit``); MCAP: ``compression`` (``none``,
    ``zstd``, ``lz4``), ``rate_hz`` (log-time spacing of frames without receive times),
    ``metadata`` (session), ``names`` (avatar names, or a callable giving them); CSV:
    ``compresslevel``, ``main_avatar``; BVH: ``rotation_order``, ``offsets``, ``displacement``,
    ``rate_hz``, ``lost_sidecar``, ``decimals`` (docs/BVH_EXPORT.md). An unknown kind or an
    option the kind does not take raises ``CaptureError``.
    """
    k = _kind(path, kind, write=True)
    return k.create(path, **k.check_options(path, options, write=True))


__all__ = ["create_capture", "open_capture"]

"""The table of capture kinds: the one place that maps a file to CSV, MCAP, Parquet or BVH.

Every part of the project that opens or creates a capture (``open_capture``, ``create_capture``,
replay, record, info, convert) asks this table; nothing else tests a file name's extension or a
file's first bytes. A kind is chosen by the file's name; ``sniff=True`` (``info``, and
``open_capture`` for a name that says nothing) looks at the file's first bytes first, so that a
renamed take is still recognised. Adding a kind is one row here plus its reader and writer.

This module imports nothing heavy: the readers and writers are named, and imported on first use.
"""

from __future__ import annotations

import gzip
import importlib
import os
import re
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import MocapstreamError


class CaptureError(MocapstreamError, ValueError):
    """A capture that cannot be opened as asked (unknown kind, empty, wrong kind for its
    content, an option its kind does not take)."""


def _head(path: Path, n: int = 64) -> bytes:
    """The first ``n`` bytes of the file, inflated when it is gzip (OSError when unreadable)."""
    with open(path, "rb") as f:
        magic = f.read(2)
        f.seek(0)
        if magic == b"\x1f\x8b":
            try:
                with gzip.open(f) as z:
                    return z.read(n)
            except (OSError, EOFError, zlib.error):
                return b""
        return f.read(n)


def _looks_mcap(head: bytes) -> bool:
    return head.startswith(b"\x89MCAP")


def _looks_bvh(head: bytes) -> bool:
    return head.lstrip().upper().startswith(b"HIERARCHY")


def _looks_parquet(head: bytes) -> bool:
    return head.startswith(b"PAR1")


def _looks_csv(head: bytes) -> bool:
    """A dataset CSV starts with ``Frame-No`` (after a BOM), or with Axis Studio's frame-count
    line before it."""
    head = head.removeprefix(b"\xef\xbb\xbf")
    return head.startswith(b"Frame-No") or re.match(rb"\d+\s*\r?\n", head) is not None


@dataclass(frozen=True)
class CaptureKind:
    """One kind of capture file: its names, how its content starts, what reads and writes it.

    ``reader`` / ``writer`` are ``"module:attribute"`` (imported on first use) of a callable
    ``(path, **options)``; ``writer`` is None for a kind that is read only.
    ``holds`` is what its reader yields natively: ``"records"`` (FRAME_DTYPE) or ``"poses"``.
    ``read_options`` / ``write_options``: the keywords its reader / writer take, so that an
    option a kind does not take is refused by name before anything opens.
    """

    name: str
    extensions: tuple[str, ...]
    looks_like: Callable[[bytes], bool]
    reader: str
    writer: str | None
    read_options: frozenset[str]
    write_options: frozenset[str] = frozenset()
    holds: str = "records"
    #: ``"module:function"`` of ``(path, **options) -> dict``: what ``mocapstream info`` shows.
    summary: str = ""
    #: Whether a recorder may write it: readable under its final name while it grows, and
    #: after a kill (a Parquet file is readable only once its footer is written, a BVH file
    #: once its header holds the frame count and offsets).
    live: bool = True
    #: How messages name the kind ("MCAP", "Parquet"); the name in capitals when empty.
    label: str = ""

    @property
    def title(self) -> str:
        return self.label or self.name.upper()

    def check_options(self, path: str | os.PathLike[str], options: dict[str, Any], *,
                      write: bool = False) -> dict[str, Any]:
        """``options`` without the ones set to None; one this kind does not take raises
        ``CaptureError`` naming it and the kinds that take it."""
        allowed = self.write_options if write else self.read_options
        given = {k: v for k, v in options.items() if v is not None}
        for key in given:
            if key not in allowed:
                takers = [k.title for k in KINDS.values()
                          if key in (k.write_options if write else k.read_options)]
                where = f" (it applies to {', '.join(takers)} only)" if takers else ""
                raise CaptureError(f"{path}: a {self.title} capture takes no "
                                   f"{key}={where}")
        return given

    def matches_name(self, path: str | os.PathLike[str]) -> bool:
        name = Path(path).name.lower()
        return any(name.endswith(ext) and len(name) > len(ext) for ext in self.extensions)

    def _load(self, target: str) -> Callable[..., Any]:
        module, attr = target.split(":")
        return getattr(importlib.import_module(module), attr)

    def open(self, path: str | os.PathLike[str], **options: Any) -> Any:
        """A reader of this kind for ``path`` (see ``open_capture``)."""
        return self._load(self.reader)(path, **options)

    def summarise(self, path: str | os.PathLike[str], **options: Any) -> dict:
        """What the file holds, read in full (frames, rate, integrity...), as a dict."""
        return self._load(self.summary)(path, **options)

    def create(self, path: str | os.PathLike[str], **options: Any) -> Any:
        """A sink of this kind for ``path`` (see ``create_capture``)."""
        if self.writer is None:
            raise CaptureError(f"{path}: {self.title} files are read, not written")
        return self._load(self.writer)(path, **options)


#: Every kind, in the order content sniffing tries them (MCAP's magic is the surest).
KINDS: dict[str, CaptureKind] = {
    k.name: k
    for k in (
        CaptureKind("mcap", (".mcap",), _looks_mcap,
                    "mocapstream.capture.readers:McapCaptureReader",
                    "mocapstream.capture.sinks:McapSink",
                    frozenset({"avatar", "skip_damaged", "strict"}),
                    frozenset({"metadata", "overwrite", "names", "compression", "rate_hz",
                               "skeleton", "staging", "foxglove"}),
                    summary="mocapstream.capture.mcap:mcap_info"),
        CaptureKind("bvh", (".bvh", ".bvh.gz"), _looks_bvh,
                    "mocapstream.capture.readers:BvhCaptureReader",
                    "mocapstream.capture.bvh_writer:BvhSink",
                    frozenset({"avatar", "avatar_name", "skeleton", "rotation_order"}),
                    frozenset({"overwrite", "skeleton", "staging", "main_avatar",
                               "rotation_order", "displacement", "offsets", "rate_hz",
                               "lost_sidecar", "decimals", "compresslevel"}),
                    holds="poses", summary="mocapstream.capture.bvh_file:bvh_info",
                    live=False),
        CaptureKind("csv", (".csv", ".csv.gz"), _looks_csv,
                    "mocapstream.capture.readers:CsvCaptureReader",
                    "mocapstream.capture.sinks:CsvSink",
                    frozenset({"avatar", "skeleton", "strict", "check_count"}),
                    frozenset({"overwrite", "skeleton", "staging", "main_avatar",
                               "compresslevel"}),
                    summary="mocapstream.capture.csv_info:csv_info"),
        CaptureKind("parquet", (".parquet",), _looks_parquet,
                    "mocapstream.capture.parquet:ParquetCaptureReader",
                    "mocapstream.capture.parquet:ParquetSink",
                    frozenset({"avatar", "skeleton"}),
                    frozenset({"overwrite", "skeleton", "staging", "main_avatar", "metadata",
                               "rate_hz", "names"}),
                    summary="mocapstream.capture.parquet:parquet_info", live=False,
                    label="Parquet"),
    )
}


def _expected(writable: bool) -> str:
    order = sorted(KINDS.values(), key=lambda k: (k.holds != "records", k.name))  # csv, mcap, bvh
    exts = [e for k in order if k.writer is not None or not writable
            for e in sorted(k.extensions, key=len)]
    return ", ".join(exts[:-1]) + " or " + exts[-1]


def capture_kind(
    path: str | os.PathLike[str],
    *,
    sniff: bool = False,
    writable: bool = False,
    what: str = "kind of capture",
) -> CaptureKind:
    """The kind of capture ``path`` is, by its name (``take.csv.gz`` is CSV).

    ``sniff``: the file's first bytes decide first (MCAP magic, BVH ``HIERARCHY``, a CSV
    header), then its name; an unreadable file raises its OSError. ``writable``: only kinds
    that can be written. An unknown kind raises ``CaptureError`` ("<path>: unknown <what>").
    """
    kinds = [k for k in KINDS.values() if k.writer is not None or not writable]
    if sniff:
        head = _head(Path(path))
        for k in kinds:
            if k.looks_like(head):
                return k
    for k in kinds:
        if k.matches_name(path):
            return k
    raise CaptureError(f"{path}: unknown {what} (expected {_expected(writable)})")


def split_name(path: str | os.PathLike[str]) -> tuple[str, str]:
    """``take.csv.gz`` -> (``take``, ``.csv.gz``): a capture's extension is kept whole (other
    names split at their last suffix), so that derived names keep the kind."""
    p = Path(path)
    name = p.name
    for ext in sorted((e for k in KINDS.values() for e in k.extensions), key=len, reverse=True):
        if name.lower().endswith(ext) and len(name) > len(ext):
            return name[: -len(ext)], name[-len(ext) :]
    return p.stem, p.suffix


def is_compressed_name(path: str | os.PathLike[str]) -> bool:
    """Whether a capture's name asks for gzip (``.csv.gz``, ``.bvh.gz``)."""
    return split_name(path)[1].lower().endswith(".gz")


__all__ = ["KINDS", "CaptureError", "CaptureKind", "capture_kind", "is_compressed_name",
           "split_name"]

"""``mocapstream convert IN OUT``: MCAP capture <-> dataset CSV (and MCAP -> MCAP, CSV -> CSV).

CSV output follows ``record``'s rule: the first avatar writes OUT exactly, any other avatar k
writes ``<stem>.avatar<k><suffix>`` next to it. CSV input carries no avatar index in the dataset
layout; ``--avatar`` sets it for the MCAP channel.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

HELP = "Convert a capture between MCAP and CSV (.csv, .csv.gz), with a progress bar."

LIVE = False  # finite work: Ctrl-C leaves no output and is status 130


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", help="capture to read: .mcap, .csv or .csv.gz")
    parser.add_argument("output", help="file to write: .mcap, .csv or .csv.gz")
    parser.add_argument("--overwrite", action="store_true", help="replace existing output")
    parser.add_argument(
        "--progress",
        action="store_true",
        help="show the progress bar even when stderr is not a terminal",
    )
    from .contract import non_negative_int, positive_float

    parser.add_argument("--avatar", type=non_negative_int, metavar="N",
                        help="avatar index for CSV input")
    parser.add_argument(
        "--rate",
        type=positive_float,
        default=60.0,
        metavar="HZ",
        help="MCAP log-time spacing for frames without receive times (default 60)",
    )
    parser.add_argument("--json", action="store_true", help="print a JSON summary")
    parser.add_argument(
        "--skip-damaged",
        action="store_true",
        help="MCAP input: skip damaged chunks (counted and reported) instead of stopping",
    )
    parser.add_argument(
        "--compression",
        choices=("none", "zstd", "lz4"),
        default="none",
        help="MCAP output chunk compression (default none)",
    )


class Progress:
    """A one-line progress bar on a stream (no dependency), redrawn at most 10 times a second."""

    def __init__(self, total: int | None, stream: IO[str], enabled: bool, unit: str = "frames"):
        self.total = total
        self.stream = stream
        self.enabled = enabled
        self.unit = unit
        self.done = 0
        self.started = time.monotonic()
        self._drawn = 0.0

    def update(self, n: int) -> None:
        self.done += n
        now = time.monotonic()
        if self.enabled and now - self._drawn >= 0.1:
            self._drawn = now
            self._draw(now)

    def _draw(self, now: float) -> None:
        rate = self.done / max(now - self.started, 1e-9)
        text = f"{self.done:,} {self.unit} {rate:,.0f}/s"
        if self.total:
            frac = min(self.done / self.total, 1.0)
            width = 30
            fill = int(frac * width)
            text = f"[{'#' * fill}{'.' * (width - fill)}] {100 * frac:3.0f}% {text}"
        self.stream.write("\r\x1b[K" + text)
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            if self.total and self.done < self.total:
                self.total = self.done  # the estimate was high: end at 100 %
            self._draw(time.monotonic())
            self.stream.write("\n")
            self.stream.flush()


def _kind(path: str) -> str:
    from mocapstream.capture.recorder import output_format

    return output_format(path)


def _batches(
    path: str, avatar: int | None, skip_damaged: bool = False
) -> tuple[Iterator[np.ndarray], int | None, Any]:
    """Input batches, an estimate of the frame count (for the bar), and the MCAP capture."""
    if _kind(path) == "mcap":
        from mocapstream.capture.mcap import open_mcap

        cap = open_mcap(path)
        from mocapstream.record import FRAME_DTYPE

        estimate = os.path.getsize(path) // (FRAME_DTYPE.itemsize + 31)
        return cap.batches(4096, skip_damaged=skip_damaged), estimate, cap
    from mocapstream.capture.csv import read_csv

    reader = read_csv(path, batch_size=1024, avatar=avatar or 0, allow_torn_tail=True)
    return iter(reader), None, None


def convert(
    src: str,
    dst: str,
    *,
    overwrite: bool = False,
    avatar: int | None = None,
    rate_hz: float = 60.0,
    progress: Progress | None = None,
    skip_damaged: bool = False,
    compression: str = "none",
) -> dict:
    """Convert ``src`` to ``dst`` by their extensions; returns a summary dict.

    The output appears only when complete (``capture.output_files.StagedOutputs``): a failure
    or an interruption leaves no output, and an existing ``dst`` stays as it was. A damaged MCAP
    chunk stops the conversion (``McapFormatError``) unless ``skip_damaged``; then the summary's
    ``damaged`` says what was skipped.
    """
    from mocapstream.capture.output_files import StagedOutputs, check_output
    from mocapstream.capture.recorder import CsvSink

    if Path(src).resolve() == Path(dst).resolve():
        raise ValueError("input and output are the same file")
    out_kind = _kind(dst)
    batches, estimate, cap = _batches(src, avatar, skip_damaged)
    check_output(dst, overwrite=overwrite)  # before converting anything: the error names dst
    if progress is not None:
        progress.total = estimate
    per_avatar: dict[int, int] = {}
    metadata: dict[str, str] = {"converted_from": os.path.basename(src)}
    if cap is not None:
        # the source's session metadata travels along (first batch reads it)
        first = next(batches, None)
        metadata.update({f"source.{k}": v for k, v in cap.session.items()})
        batches = _chain(first, batches)
    staging = StagedOutputs(overwrite=overwrite)
    sink: Any = None
    n = 0
    try:
        if out_kind == "mcap":
            from mocapstream.capture.mcap import McapWriter

            # frames without receive times (a dataset CSV) get log times spaced at ``rate_hz``
            sink = McapWriter(
                staging.stage(dst),
                metadata=metadata,
                overwrite=True,
                fallback_rate_hz=rate_hz,
                compression=compression,
            )
            if cap is not None:
                for ch in cap.channels.values():
                    if ch.avatar is not None and ch.name:
                        sink.set_name(ch.avatar, ch.name)
        else:
            sink = CsvSink(dst, overwrite=overwrite, staging=staging)
        for b in batches:
            sink.write(b)
            n += len(b)
            for a, c in zip(*np.unique(b["avatar"], return_counts=True), strict=True):
                per_avatar[int(a)] = per_avatar.get(int(a), 0) + int(c)
            if progress is not None:
                progress.update(len(b))
        summary = {
            "input": src,
            "output": dst,
            "frames": n,
            "per_avatar": {str(a): c for a, c in sorted(per_avatar.items())},
        }
        sink.close(summary)
        staging.commit()
    except BaseException:  # failed or interrupted (Ctrl-C, SIGTERM): leave no output
        if sink is not None:
            with contextlib.suppress(Exception):
                sink.close({"frames": n, "stop_reason": "failed"})
        staging.abort()
        raise
    if out_kind == "csv":
        summary["files"] = {str(a): p for a, p in sink.files().items()}
    else:
        summary["files"] = {str(a): dst for a in per_avatar}
    if cap is not None:
        summary["input_closed"] = cap.closed
        summary["damaged"] = cap.damage_summary() if cap.damage or cap.orphan_messages else None
        summary["damage_text"] = cap.damage_text()
    return summary


def _chain(first: np.ndarray | None, rest: Iterator[np.ndarray]) -> Iterator[np.ndarray]:
    if first is not None:
        yield first
    yield from rest


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def run(args: argparse.Namespace) -> int:
    import signal
    import warnings

    from mocapstream.capture.csv import TornRowWarning
    from mocapstream.capture.mcap import McapNotClosedWarning
    from mocapstream.errors import MocapstreamError

    from .contract import UsageError, check_readable

    check_readable(args.input)  # a missing input is said as such, not by its extension
    try:
        _kind(args.input)
    except ValueError as exc:
        raise UsageError(str(exc).replace("output format", "input format")) from None
    enabled = args.progress or sys.stderr.isatty()
    bar = Progress(None, sys.stderr, enabled)
    previous = signal.signal(signal.SIGTERM, _interrupt)  # SIGTERM cleans up as Ctrl-C does
    try:
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always", McapNotClosedWarning)
            warnings.simplefilter("always", TornRowWarning)
            summary = convert(
                args.input,
                args.output,
                overwrite=args.overwrite,
                avatar=args.avatar,
                rate_hz=args.rate,
                progress=bar,
                skip_damaged=args.skip_damaged,
                compression=args.compression,
            )
    except KeyboardInterrupt:
        if bar.done:
            bar.close()
        print(f"mocapstream convert: interrupted; {args.output} not written", file=sys.stderr)
        return 130
    except (OSError, ValueError, MocapstreamError) as exc:
        if bar.done:
            bar.close()
        from .contract import CliError, Failure, UsageError

        if isinstance(exc, ValueError) and not isinstance(exc, MocapstreamError):
            raise UsageError(str(exc)) from None  # an unknown extension, IN and OUT the same
        if getattr(exc, "offset", None) is not None:
            raise Failure(str(exc), "--skip-damaged skips it") from None
        if isinstance(exc, (OSError, CliError)):
            raise
        raise Failure(str(exc)) from None
    finally:
        signal.signal(signal.SIGTERM, previous)
    bar.close()
    for w in seen:
        print(f"mocapstream convert: warning: {w.message}", file=sys.stderr)
    damage = summary.pop("damage_text", "")
    if damage:
        print(f"mocapstream convert: {damage}", file=sys.stderr)
    if args.json:
        from .report import json_line

        body = {**summary, "per_avatar": {a: {"frames": n, "file": summary["files"].get(a)}
                                          for a, n in summary["per_avatar"].items()}}
        print(json_line("convert", "summary", body), end="")
    else:
        files = ", ".join(sorted(set(summary["files"].values()))) or args.output
        print(f"converted {summary['frames']} frames: {args.input} -> {files}", file=sys.stderr)
    return 0

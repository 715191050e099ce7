"""``mocapstream convert IN OUT``: MCAP capture <-> dataset CSV (and MCAP -> MCAP, CSV -> CSV);
a BVH motion file to either, by the forward kinematics of a live BVH stream.

CSV output follows ``record``'s rule: the first avatar writes OUT exactly, any other avatar k
writes ``<stem>.avatar<k><suffix>`` next to it. CSV input carries no avatar index in the dataset
layout; ``--avatar`` sets it for the MCAP channel.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..live.progress import Progress

HELP = "Convert a capture between MCAP and CSV (.csv, .csv.gz), or a BVH file to either."

LIVE = False  # finite work: Ctrl-C leaves no output and is status 130


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "input", help="capture to read: .mcap, .csv, .csv.gz, or a BVH motion file (.bvh, .bvh.gz)"
    )
    parser.add_argument("output", help="file to write: .mcap, .csv or .csv.gz")
    parser.add_argument("--overwrite", action="store_true", help="replace existing output")
    parser.add_argument(
        "--progress",
        action="store_true",
        help="show the progress bar even when stderr is not a terminal",
    )
    from .contract import non_negative_int, positive_float, rotation_order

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
        "--skeleton", choices=("axis-studio", "legacy"), default=None,
        help="BVH input: the file's skeleton (default: its joint names say; a contradiction "
        "is refused)",
    )
    parser.add_argument(
        "--rotation-order", default=None, metavar="ORDER", type=rotation_order,
        help="BVH input: the file's rotation order (default: its CHANNELS say; a "
        "contradiction is refused)",
    )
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


def _kind(path: str) -> str:
    from mocapstream.capture.recorder import output_format

    return output_format(path)


def _input_kind(path: str) -> str:
    """``csv``, ``mcap`` or ``bvh`` from the input's name; an unknown one names the input."""
    name = path.lower()
    if name.endswith((".bvh", ".bvh.gz")):
        return "bvh"
    try:
        return _kind(path)
    except ValueError:
        raise ValueError(
            f"{path}: unknown input format (use .mcap, .csv, .csv.gz, .bvh or .bvh.gz)"
        ) from None


def _batches(
    path: str, avatar: int | None, skip_damaged: bool = False, bvh: Any = None
) -> tuple[Iterator[np.ndarray], int | None, Any]:
    """Input batches, an estimate of the frame count (for the bar), and the MCAP capture.
    ``bvh``: the opened ``BvhMotion`` and its (skeleton, rotation order) for BVH input."""
    if bvh is not None:
        motion, skel, order = bvh
        frames = motion.to_frames(avatar or 0, skeleton=skel, rotation_order=order)
        return frames, motion.n_frames, None
    if _input_kind(path) == "mcap":
        from mocapstream.capture.mcap import open_mcap

        cap = open_mcap(path)
        from mocapstream.record import FRAME_DTYPE

        estimate = os.path.getsize(path) // (FRAME_DTYPE.itemsize + 31)
        return _numbered(cap.batches(4096, skip_damaged=skip_damaged)), estimate, cap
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
    skeleton: str | None = None,
    rotation_order: str | None = None,
) -> dict:
    """Convert ``src`` to ``dst`` by their extensions; returns a summary dict.

    A BVH motion file (``.bvh``, ``.bvh.gz``) becomes records by the forward kinematics of a
    live BVH stream (``BvhMotion.to_frames``), with the skeleton and rotation order the file
    states; ``skeleton`` / ``rotation_order`` that contradict it are refused
    (``BvhSettingsError``), and they apply to BVH input only. MCAP log times follow the file's
    Frame Time.

    The output appears only when complete (``capture.output_files.StagedOutputs``): a failure
    or an interruption leaves no output, and an existing ``dst`` stays as it was. A damaged MCAP
    chunk stops the conversion (``McapFormatError``) unless ``skip_damaged``; then the summary's
    ``damaged`` says what was skipped.
    """
    from mocapstream.capture.output_files import StagedOutputs, check_output
    from mocapstream.capture.recorder import CsvSink

    if Path(src).resolve() == Path(dst).resolve():
        raise ValueError("input and output are the same file")
    in_kind = _input_kind(src)
    out_kind = _kind(dst)
    if compression != "none" and out_kind != "mcap":
        raise ValueError(f"{dst}: --compression applies to .mcap output only")
    bvh = None
    if in_kind == "bvh":
        from mocapstream.capture.bvh_file import read_bvh

        motion = read_bvh(src, load=False)
        skel, order = motion.settings(skeleton, rotation_order)  # refuses a contradiction
        bvh = (motion, skel, order)
        rate_hz = motion.rate_hz
    elif skeleton is not None or rotation_order is not None:
        raise ValueError(f"{src}: a skeleton or rotation order applies to BVH input only")
    check_output(dst, overwrite=overwrite)  # before reading frames: the error names dst
    batches, estimate, cap = _batches(src, avatar, skip_damaged, bvh)
    if progress is not None:
        progress.total = estimate
    per_avatar: dict[int, int] = {}
    metadata: dict[str, str] = {"converted_from": os.path.basename(src)}
    if bvh is not None:
        metadata.update(skeleton=bvh[1].name, rotation_order=bvh[2],
                        records_from=f"BVH poses by forward kinematics ({bvh[2]})")
    known_rate = rate_hz if in_kind == "bvh" else None
    if in_kind == "csv":
        from mocapstream.capture.csv_info import rate_from_name

        known_rate = rate_from_name(src)
    if known_rate:  # the rate the input states (Frame Time, a rate in a CSV's name): it goes
        metadata["rate_hz"] = f"{known_rate:g}"  # along, as replay and info read it
        rate_hz = known_rate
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
            sink = CsvSink(dst, overwrite=overwrite, staging=staging,
                           skeleton=None if bvh is None else bvh[1].name)
        for b in batches:
            sink.write(b)
            n += len(b)
            for a, c in zip(*np.unique(b["avatar"], return_counts=True), strict=True):
                per_avatar[int(a)] = per_avatar.get(int(a), 0) + int(c)
            if progress is not None:
                progress.update(len(b))
        if n == 0:  # an output with nothing in it would only hide that the input was empty
            from mocapstream.errors import MocapstreamError

            raise MocapstreamError(f"{src} holds no frames: {dst} not written")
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
    if bvh is not None:
        summary["skeleton"], summary["rotation_order"] = bvh[1].name, bvh[2]
        summary["per_joint_translation"] = bvh[0].per_joint_translation
    if cap is not None:
        summary["input_closed"] = cap.closed
        summary["damaged"] = cap.damage_summary() if cap.damage or cap.orphan_messages else None
        summary["damage_text"] = cap.damage_text()
    return summary


def _numbered(batches: Iterator[np.ndarray]) -> Iterator[np.ndarray]:
    """Records without frame numbers (an MCAP made before the receiver numbered such streams by
    arrival) numbered by their position in their avatar's stream, in every output format."""
    from mocapstream.framenumbers import OrderNumbers

    order = OrderNumbers()
    for b in batches:
        yield order.fill(b)


def _chain(first: np.ndarray | None, rest: Iterator[np.ndarray]) -> Iterator[np.ndarray]:
    if first is not None:
        yield first
    yield from rest


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def run(args: argparse.Namespace) -> int:
    import signal

    previous = signal.signal(signal.SIGTERM, _interrupt)  # first: SIGTERM cleans up as Ctrl-C
    try:
        return _run(args)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _run(args: argparse.Namespace) -> int:
    import warnings

    from mocapstream.capture.csv import TornRowWarning
    from mocapstream.capture.mcap import McapNotClosedWarning
    from mocapstream.errors import MocapstreamError

    from .contract import UsageError, check_readable

    check_readable(args.input)  # a missing input is said as such, not by its extension
    try:
        _input_kind(args.input)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    enabled = args.progress or sys.stderr.isatty()
    bar = Progress(None, sys.stderr, enabled)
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
                skeleton=args.skeleton,
                rotation_order=args.rotation_order,
            )
    except KeyboardInterrupt:
        if bar.done:
            bar.close()
        print(f"mocapstream convert: interrupted; {args.output} not written", file=sys.stderr)
        return 130
    except (OSError, ValueError, MocapstreamError) as exc:
        if bar.done:
            bar.close()
        from mocapstream.capture.bvh_file import BvhSettingsError

        from .contract import CliError, Failure, UsageError

        if isinstance(exc, BvhSettingsError) or (
            isinstance(exc, ValueError) and not isinstance(exc, MocapstreamError)
        ):  # an unknown extension, IN and OUT the same, an option the BVH file contradicts
            raise UsageError(str(exc)) from None
        if getattr(exc, "skippable", False):
            raise Failure(str(exc), "--skip-damaged reads past it") from None
        if isinstance(exc, (OSError, CliError)):
            raise
        raise Failure(str(exc)) from None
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

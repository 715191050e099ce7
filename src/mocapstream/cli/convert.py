"""``mocapstream convert IN OUT``: MCAP capture <-> dataset CSV (and MCAP -> MCAP, CSV -> CSV);
a BVH motion file to either, by the forward kinematics of a live BVH stream; any of them to a BVH
motion file for animation tools (``capture.bvh_writer``); any of them <-> Parquet for analysis
(the ``dataframe`` extra; one file per avatar, docs/DATAFRAME.md).

The conversion is the library's ``mocapstream.convert`` (``capture/convert.py``): this parses the
arguments, calls it with a progress bar, and reports (warnings, damage, the summary).
CSV output follows ``record``'s rule: the first avatar writes OUT exactly, any other avatar k
writes ``<stem>.avatar<k><suffix>`` next to it. CSV input carries no avatar index in the dataset
layout; ``--avatar`` sets it for the MCAP channel.
"""

from __future__ import annotations

import argparse
import sys

from ..capture.convert import convert
from ..live.progress import Progress

HELP = ("Convert a capture between MCAP, CSV (.csv, .csv.gz) and Parquet, a BVH file to any "
        "of them, or any of them to BVH.")

LIVE = False  # finite work: Ctrl-C leaves no output and is status 130


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "input", help="capture to read: .mcap, .csv, .csv.gz, .parquet, or a BVH motion file "
        "(.bvh, .bvh.gz)"
    )
    parser.add_argument("output", help="file to write: .mcap, .csv, .csv.gz, .parquet (needs "
                        "the dataframe extra) or BVH (.bvh, .bvh.gz); one file per avatar, as "
                        "CSV, for CSV, Parquet and BVH")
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
        default=None,  # 60; None: not given (a BVH output's note says so)
        metavar="HZ",
        help="the rate of an input that states none (a CSV without a rate in its name): "
        "recorded in an MCAP or Parquet output, the log-time spacing of frames without "
        "receive times, a BVH output's Frame Time (default: 60 Hz spacing, no rate recorded)",
    )
    parser.add_argument("--json", action="store_true", help="print a JSON summary")
    parser.add_argument(
        "--skeleton", choices=("axis-studio", "legacy"), default=None,
        help="BVH input: the file's skeleton (default: its joint names say; a contradiction "
        "is refused); BVH output: the joint tree, which must be the input's (default: the "
        "input's)",
    )
    parser.add_argument(
        "--rotation-order", default=None, metavar="ORDER", type=rotation_order,
        help="BVH output: the Euler order written (default YXZ, as Axis Studio writes); "
        "BVH input to CSV/MCAP: the file's order (default: its CHANNELS say; a contradiction "
        "is refused)",
    )
    parser.add_argument(
        "--offsets", choices=("median", "first", "standard"), default=None,
        help="BVH output: the OFFSETs: per-joint median over the frames (default), the first "
        "frame that has the joint, or the standard body's",
    )
    parser.add_argument(
        "--displacement", action="store_true",
        help="BVH output: 6 channels on every joint (its per-frame offset too); default: Hips "
        "6, the others 3 (rotations only)",
    )
    parser.add_argument(
        "--lost-sidecar", action="store_true",
        help="BVH output: BVH has no place for Lost flags; write them to <stem>.lost.csv next "
        "to each file (Frame-No, then 0/1 per segment, empty when unknown)",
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
    parser.add_argument(
        "--foxglove",
        action="store_true",
        help="MCAP output: also write each avatar's Foxglove channels (/avatar/<i>/tf, "
        "/avatar/<i>/skeleton; needs the foxglove extra)",
    )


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
    from ..capture.convert import check_paths

    try:
        check_paths(args.input, args.output, compression=args.compression,
                    foxglove=args.foxglove, offsets=args.offsets,
                    displacement=args.displacement, lost_sidecar=args.lost_sidecar)
    except ValueError as exc:  # an unknown kind of file, --compression or --foxglove for CSV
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
                foxglove=args.foxglove,
                offsets=args.offsets,
                displacement=args.displacement,
                lost_sidecar=args.lost_sidecar,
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
        from mocapstream.capture.convert import ConvertOptionError

        from .contract import CliError, Failure, UsageError

        # usage (2) is the arguments' fault only: IN and OUT the same, an option for another
        # kind, a skeleton or order the input contradicts; what the data does wrong is 1
        if isinstance(exc, (BvhSettingsError, ConvertOptionError)):
            raise UsageError(str(exc)) from None
        if getattr(exc, "skippable", False):
            raise Failure(str(exc), "--skip-damaged reads past it") from None
        if isinstance(exc, (OSError, CliError)):
            raise
        raise Failure(str(exc)) from None
    bar.close()
    for w in seen:
        print(f"mocapstream convert: warning: {w.message}", file=sys.stderr)
    for note in _bvh_notes(summary, rate_given=args.rate is not None):
        print(f"mocapstream convert: note: {note}", file=sys.stderr)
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


def _bvh_notes(summary: dict, *, rate_given: bool = False) -> list[str]:
    """What a BVH output could not take from the capture, said (nothing succeeds silently)."""
    from mocapstream.capture.bvh_writer import MAX_VALUE
    from mocapstream.capture.kinds import capture_kind

    notes = []
    per_avatar = summary.get("bvh_output", {})
    if per_avatar and summary.get("rate_origin") == "rate_hz" and not rate_given:
        rate = next(iter(per_avatar.values()))["rate_hz"]
        csv = capture_kind(summary["input"]).name == "csv"
        notes.append(f"the input states no rate: Frame Time is 1/{rate:g} s (give --rate)"
                     + ("; a CSV states its rate only in its name, e.g. take-120hz.csv"
                        if csv else ""))
    for a, s in per_avatar.items():
        std = s["offsets_from_standard"]
        if std:
            notes.append(f"avatar {a}: {len(std)} joints have no position in the capture "
                         f"({', '.join(std[:3])}{' ...' if len(std) > 3 else ''}): their "
                         "OFFSETs are the standard body's")
        if s["held_rotations"] or s["held_positions"]:
            notes.append(f"avatar {a}: {s['held_rotations']} NaN joint rotations and "
                         f"{s['held_positions']} NaN positions held at their last value")
        if s.get("held_out_of_range"):
            notes.append(f"avatar {a}: {s['held_out_of_range']} positions or offsets beyond "
                         f"{MAX_VALUE:g} cm or infinite held at their last value")
    return notes


__all__ = ["HELP", "LIVE", "add_arguments", "convert", "run"]

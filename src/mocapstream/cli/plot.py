"""``mocapstream plot CAPTURE --out FILE``: a capture's Lost map, joint trajectories, skeleton
snapshots and receive timing as one PNG, SVG or PDF (docs/PLOT.md).

The figure is ``mocapstream.plot.render``'s; this parses the arguments and reports. matplotlib
(the ``plot`` extra) is imported when the command runs, never by ``--help``.
"""

from __future__ import annotations

import argparse
import sys

HELP = "Plot a capture (.csv, .csv.gz, .mcap, .bvh): Lost map, trajectories, skeleton, timing"

LIVE = False  # finite work: Ctrl-C leaves no output and is status 130

PANELS = ("lost", "trajectories", "skeleton", "timing")  # plot.api.PANELS, without its import


def _times(text: str) -> list[float]:
    """``--at 1.5,3.0``: times of 0 or more."""
    from .contract import non_negative_float

    parts = [p.strip() for p in text.split(",") if p.strip()]
    if not parts:
        raise argparse.ArgumentTypeError(f"expected times such as 1.5,3.0, got {text!r}")
    return [non_negative_float(p) for p in parts]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from .contract import non_negative_int, positive_float

    parser.add_argument("capture", metavar="CAPTURE",
                        help="capture to plot: .csv, .csv.gz, .mcap, or a BVH file (.bvh, .bvh.gz)")
    parser.add_argument("--out", required=True, metavar="FILE",
                        help="image to write; its extension says the format: .png, .svg, .pdf")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    parser.add_argument("--panels", metavar="LIST", default=None,
                        help=f"panels to draw, comma-separated, of {','.join(PANELS)} "
                        "(default: every panel the capture has data for)")
    parser.add_argument("--joints", metavar="LIST", default=None,
                        help="joints whose positions to draw (default "
                        "Hips,RightHand,LeftHand,RightFoot,LeftFoot)")
    parser.add_argument("--at", metavar="SECONDS", type=_times, default=None,
                        help="times of the skeleton snapshots, comma-separated, e.g. 1.5,3.0 "
                        "(default: the middle of the capture)")
    parser.add_argument("--avatar", type=non_negative_int, metavar="N", default=None,
                        help="avatar to plot (default: the first the capture holds)")
    parser.add_argument("--rate", type=positive_float, metavar="HZ", default=None,
                        help="frame rate for the time axis (default: the capture's; a CSV's "
                        "from its receive times or a rate in its name)")
    parser.add_argument("--dpi", type=positive_float, default=100.0,
                        help="PNG resolution, dots per inch (default 100)")
    parser.add_argument("--json", action="store_true", help="print a JSON summary")


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def run(args: argparse.Namespace) -> int:
    import signal

    previous = signal.signal(signal.SIGTERM, _interrupt)  # SIGTERM cleans up as Ctrl-C does
    try:
        return _run(args)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _run(args: argparse.Namespace) -> int:
    import os

    from ..plot.api import PlotError, check_panels, output_format, render
    from .contract import Failure, UsageError, check_readable

    try:  # the command line first: nothing is read for a figure that cannot be made
        output_format(args.out)
        check_panels(args.panels)
    except PlotError as exc:
        raise UsageError(f"--{exc.option}: {exc.message}") from None
    if os.path.exists(args.out) and not args.overwrite:
        raise FileExistsError(f"{args.out} exists (pass --overwrite to replace it)")
    check_readable(args.capture)
    from ..capture.kinds import CaptureError, capture_kind

    try:  # by name, else by content (a renamed take), as open_capture reads it
        capture_kind(args.capture, sniff=True)
    except CaptureError:
        raise UsageError(f"{args.capture}: not a capture (no CSV header, MCAP magic or BVH "
                         "HIERARCHY)", "give a .csv, .csv.gz, .mcap or .bvh file") from None
    try:
        done = render(args.capture, panels=args.panels, joints=args.joints, at=args.at,
                      avatar=args.avatar, rate=args.rate, out=args.out,
                      overwrite=args.overwrite, dpi=args.dpi)
    except PlotError as exc:
        if exc.option is None:
            raise Failure(exc.message) from None
        raise UsageError(f"--{exc.option}: {exc.message}") from None
    s = done.summary
    if args.json:
        from .report import json_line

        print(json_line("plot", "summary", s), end="")
    else:
        what = ", ".join(s["panels"])
        print(f"plotted {s['frames']} frames of avatar {s['avatar']} ({what}): "
              f"{args.capture} -> {args.out}", file=sys.stderr)
        for note in s["notes"]:
            print(f"mocapstream plot: note: {note}", file=sys.stderr)
    return 0


__all__ = ["HELP", "LIVE", "add_arguments", "run"]

"""``mocapstream synth``: a synthetic capture on demand (``capture.synthetic``), so that a test
gets the capture it needs (240 Hz, two performers, heavy loss) without a suit.

The motion is ``mocapstream.synth``'s walking performer (docs/CLI.md lists what moves); the file
is the same bytes for the same arguments.
"""

from __future__ import annotations

import argparse
import sys

HELP = "Write a synthetic capture (walk, arm swing, fingers, Lost bursts), the same for a seed."

LIVE = False  # finite work: Ctrl-C is status 130

#: Longest capture the command writes (a typo such as --seconds 36000 should not fill a disk).
MAX_SECONDS = 3600.0
#: The most frames (all performers) one run builds; they are built in memory, 4808 bytes each.
MAX_FRAMES = 2_000_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from .contract import non_negative_int, positive_float, positive_int

    parser.add_argument("--out", required=True, metavar="PATH",
                        help="file to write: .mcap, .csv, .csv.gz, or BVH (.bvh, .bvh.gz: no "
                        "Lost flags, no sensor fields); another performer of a CSV or BVH "
                        "goes to <stem>.avatar<k><ext>")
    parser.add_argument("--seconds", type=positive_float, default=10.0, metavar="S",
                        help=f"length of the capture (default 10, at most {MAX_SECONDS:g})")
    parser.add_argument("--rate", type=positive_float, default=60.0, metavar="HZ",
                        help="frame rate (default 60)")
    parser.add_argument("--performers", type=positive_int, default=1, metavar="N",
                        help="performers, avatars 0..N-1 (default 1)")
    parser.add_argument("--lost-bursts", type=non_negative_int, default=None, metavar="K",
                        help="exactly K Lost bursts per performer (default: about 0.8 per "
                        "second, at least one)")
    parser.add_argument("--seed", type=non_negative_int, default=0, metavar="X",
                        help="random seed (default 0): the same seed, the same file")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing file")
    parser.add_argument("--json", action="store_true", help="print a JSON summary")


def run(args: argparse.Namespace) -> int:
    import contextlib
    from pathlib import Path

    from ..capture.kinds import CaptureError, capture_kind
    from ..capture.synthetic import write_synthetic
    from ..synth import LOST_MIN_FRAMES, BurstsDoNotFit
    from .contract import UsageError

    out = Path(args.out)
    with contextlib.suppress(CaptureError):  # by its name (the file need not exist)
        kind = capture_kind(out)
        if kind.writer is None:
            raise UsageError(f"{out}: cannot write {kind.title} files")
    try:
        kind = capture_kind(out, writable=True)
    except CaptureError as exc:
        raise UsageError(str(exc)) from None
    if args.seconds > MAX_SECONDS:
        raise UsageError(f"--seconds {args.seconds:g} is more than {MAX_SECONDS:g}")
    n = max(1, round(args.seconds * args.rate))
    if n * args.performers > MAX_FRAMES:  # built in memory: 4808 bytes a frame
        raise UsageError(f"{n * args.performers} frames (--seconds x --rate x --performers) "
                         f"is more than {MAX_FRAMES}; write shorter captures")
    if args.lost_bursts and n < LOST_MIN_FRAMES + 2:
        raise UsageError(f"{n} frames cannot hold a Lost burst ({LOST_MIN_FRAMES} frames with a "
                         "good frame on each side): give more --seconds")
    if out.exists() and not args.overwrite:
        raise UsageError(f"{out} exists; give --overwrite to replace it")
    try:  # the sink refuses any existing file (each performer's of a CSV) without --overwrite
        files = write_synthetic(out, args.seconds, args.rate, performers=args.performers,
                                lost_bursts=args.lost_bursts, seed=args.seed,
                                overwrite=args.overwrite)
    except BurstsDoNotFit as exc:
        raise UsageError(str(exc), "ask for fewer --lost-bursts or more --seconds") from None
    body = {"out": str(out), "files": {str(a): str(p) for a, p in files.items()},
            "frames": n * args.performers, "frames_per_performer": n, "rate_hz": args.rate,
            "performers": args.performers, "lost_bursts": args.lost_bursts, "seed": args.seed}
    if kind.name == "csv":
        _csv_rate_note(out, args.rate)
    if args.json:
        from .report import json_line

        sys.stdout.write(json_line("synth", "summary", body))
    else:
        where = ", ".join(sorted({str(p) for p in files.values()}))
        print(f"wrote {n} frames x {args.performers} performer(s) at {args.rate:g} Hz "
              f"(seed {args.seed}) to {where}", file=sys.stderr)
    return 0


def _csv_rate_note(out: object, rate: float) -> None:
    """A dataset CSV has no receive times: only its name can state its rate, and readers take
    60 Hz when nothing does; a rate they would get wrong is said."""
    from ..capture.csv_info import rate_from_name
    from ..capture.kinds import split_name

    if rate == 60.0 or rate_from_name(str(out)) == rate:
        return
    stem, ext = split_name(str(out))
    print(f"mocapstream synth: note: a CSV carries no rate: readers take 60 Hz unless its name "
          f"states it (e.g. {stem}-{rate:g}hz{ext}) or are told (--rate, --fps)", file=sys.stderr)

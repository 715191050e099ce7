"""``mocapstream info PATH``: what a capture holds. CSV: frames, rate, duration, gaps and Lost per
segment; MCAP (as ``mocapstream record`` writes it): frames per avatar, session, closed or not,
chunks and CRCs; Parquet: frames per avatar, rate, Lost, the session; BVH motion file: frames,
rate, joints, skeleton, rotation order, whether every joint carries translation. A damaged
MCAP file (a chunk or CRC that does not check) is reported in full (which chunks, at which byte
offsets, frames lost) and the exit status is 1."""

from __future__ import annotations

import argparse
import sys
from typing import Any

HELP = ("Summarise a capture (.csv, .csv.gz, .mcap, .parquet, .bvh): frames, rate, duration, "
        "gaps, Lost")

LIVE = False  # finite work: Ctrl-C is "interrupted" (130)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", metavar="PATH",
                        help="capture (.csv, .csv.gz, .mcap, .parquet, or a BVH motion file "
                        ".bvh/.bvh.gz)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    from .contract import positive_float

    parser.add_argument(
        "--rate",
        type=positive_float,
        metavar="HZ",
        default=None,
        help="frame rate of the capture (the CSV does not store one; default: a rate written "
        "in the file name such as walk-60hz.csv.gz, else unknown)",
    )
    parser.add_argument(
        "--skeleton",
        choices=("axis-studio", "legacy"),
        default=None,
        help="segment names to expect (default: detected from the header)",
    )


def run(args: argparse.Namespace) -> int:
    from ..capture.kinds import CaptureError, capture_kind
    from .contract import UsageError

    try:  # by content first, so that a renamed take is still recognised
        kind = capture_kind(args.path, sniff=True)
    except CaptureError:
        raise UsageError(f"{args.path}: not a capture (no CSV header, MCAP or Parquet magic or "
                         "BVH HIERARCHY)", "give a .csv, .csv.gz, .mcap, .parquet or .bvh file"
                         ) from None
    except OSError as exc:
        raise _failure(args.path, exc) from None
    if kind.name == "mcap":
        return _run_mcap(args, kind)
    if kind.name == "bvh":
        return _run_bvh(args, kind)
    if kind.name == "parquet":
        return _run_parquet(args, kind)
    try:
        info = kind.summarise(args.path, rate_hz=args.rate, skeleton=args.skeleton)
    except OSError as exc:
        raise _failure(args.path, exc) from None
    if args.json:
        print(info_line(info), end="")
    else:
        print(format_info(info), file=sys.stderr)  # human text on stderr, JSON on stdout
    return 0


def _failure(path: str, exc: OSError) -> Exception:
    """The contract's line for a file that cannot be read, naming it."""
    from .contract import Failure, describe

    return Failure(f"{path}: {describe(exc)[1].removeprefix(f'{path}: ')}")


def _run_bvh(args: argparse.Namespace, kind: Any) -> int:
    from ..capture.bvh_file import BvhFormatError
    from .contract import Failure, UsageError
    from .report import json_line

    if args.rate is not None or args.skeleton is not None:
        raise UsageError(f"{args.path}: a BVH file states its rate and skeleton",
                         "--rate and --skeleton are for CSV input")
    try:
        info = kind.summarise(args.path)
    except (BvhFormatError, OSError) as exc:
        raise Failure(str(exc)) from None
    if args.json:
        print(json_line("info", "info", info), end="")
        return 0
    rows = [
        ("kind", "BVH motion file"),
        ("frames", str(info["frames"])),
        ("rate", f"{info['rate_hz']:g} Hz (Frame Time {info['frame_time_s']:g} s)"),
        ("duration", f"{info['duration_s']:.3f} s"),
        ("joints", f"{info['joints']} ({info['channels']} channels a frame)"
         + ("; a Reference node" if info["reference_node"] else "")),
        ("skeleton", info["skeleton"] or "unknown (no Spine3 or Neck1 joint)"),
        ("rotation", info["rotation_order"] or "mixed (joints use different orders)"),
        ("translation", "every joint (6 channels each)" if info["per_joint_translation"]
         else "root only" if info["root_translation"] else "none"),
        ("positions", f"from {info['positions']}"),
    ]
    print("\n".join([info["path"], *(f"  {k:<11} {v}" for k, v in rows)]), file=sys.stderr)
    return 0


def _run_parquet(args: argparse.Namespace, kind: Any) -> int:
    from ..capture.parquet import ParquetFormatError
    from .contract import Failure

    try:
        info = kind.summarise(args.path, rate_hz=args.rate, skeleton=args.skeleton)
    except (ParquetFormatError, OSError) as exc:
        raise Failure(str(exc)) from None
    if args.json:
        print(info_line(info), end="")
        return 0
    lines = [info["path"], f"  {'kind':<10} Parquet ({info['row_groups']} row groups, "
             f"{info['columns']} columns)", f"  {'skeleton':<10} {info['skeleton']}"]
    frames = f"{info['frames']}"
    if info["frames"]:
        frames += f" (Frame-No {info['first_frame']} .. {info['last_frame']})"
    lines.append(f"  {'frames':<10} {frames}")
    for avatar, n in info["per_avatar"].items():
        lines.append(f"  {'avatar ' + avatar:<10} {n} frames")
    rate = info["rate_hz"]
    lines.append(f"  {'rate':<10} " + (f"{rate:.6g} Hz (from the {info['rate_source']})" if rate
                                       else "unknown (give --rate HZ)"))
    if info["duration_s"] is not None:
        lines.append(f"  {'duration':<10} {info['duration_s']:.3f} s")
    lost = info["lost_percent_all"]
    lines.append(f"  {'Lost':<10} " + ("unknown in every frame" if lost is None else
                                       f"{lost:.2f} % of segment-frames"
                                       + (f"; {info['lost_unknown_frames']} frames with unknown "
                                          "Lost" if info["lost_unknown_frames"] else "")))
    for key, value in sorted(info["session"].items()):
        lines.append(f"  {key:<10} {_readable(key, value)}")
    print("\n".join(lines), file=sys.stderr)
    return 0


def _run_mcap(args: argparse.Namespace, kind: Any) -> int:
    from ..capture.mcap import McapFormatError
    from .contract import Failure

    try:
        info = kind.summarise(args.path)
    except (McapFormatError, OSError) as exc:
        raise Failure(f"{args.path}: {exc}") from None
    damaged = info["damaged"]
    if args.json:
        print(info_line(info), end="")
        return 1 if damaged else 0
    lines = [info["path"], f"  {'frames':<10} {info['frames']}"]
    for avatar, n in info["per_avatar"].items():
        rate = info.get("rate_hz", {}).get(avatar)
        at = f" at {rate:.6g} Hz (receive times)" if rate else ""
        lines.append(f"  {'avatar ' + avatar:<10} {n} frames{at}")
    if info["duration_s"] is not None:
        lines.append(f"  {'duration':<10} {info['duration_s']:.3f} s (receive times)")
    if _positions(info):
        lines.append(f"  {'positions':<10} {_positions(info)}")
    for topic, other in (info.get("other_channels") or {}).items():  # e.g. --foxglove's
        lines.append(f"  {'channel':<10} {topic}: {other['messages']} messages "
                     f"({other['schema'] or 'no schema'})")
    for key, value in sorted((info["session"] or {}).items()):
        lines.append(f"  {key:<10} {_readable(key, value)}")
    if not info["closed"]:
        lines.append(f"  {'note':<10} the file was not closed (recorder killed?): "
                     "every whole message is counted")
    lines.append(f"  {'integrity':<10} {_integrity(info['integrity'])}")
    if damaged:
        lost = damaged["messages_lost"]
        if damaged["chunks"]:
            lines.append(f"  {'DAMAGED':<10} {damaged['chunks']} chunk(s), "
                         f"{'an unknown number of' if lost is None else lost} frames not counted")
        for part in damaged["parts"]:
            lines.append(f"  {'':<10} {part['what']} at byte {part['offset']}: {part['reason']}")
        if damaged["orphan_messages"]:
            lines.append(f"  {'':<10} {damaged['orphan_messages']} messages on channels whose "
                         "definition was lost")
    print("\n".join(lines), file=sys.stderr)
    if damaged:
        print(f"mocapstream info: {args.path}: the file is damaged (see above)", file=sys.stderr)
    return 1 if damaged else 0


def _readable(key: str, value: Any) -> Any:
    """A wall time in ns since the epoch (``*_wall_ns``) as a date and time, UTC."""
    if key.endswith("_wall_ns"):
        import datetime as dt

        try:
            t = dt.datetime.fromtimestamp(int(value) / 1e9, tz=dt.timezone.utc)
        except (TypeError, ValueError, OverflowError, OSError):
            return value
        return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")
    return value


def _positions(info: dict[str, Any]) -> str | None:
    """Words for joint positions that are NaN throughout (None when every segment has some)."""
    n = info.get("joint_posi_segments")
    if n is None or n == 59:
        return None
    if n == 1:
        return ("joint_posi NaN for every joint but Hips (the source sent no others: a BVH "
                "stream without per-joint translation, or an LSL stream without them)")
    return f"joint_posi NaN throughout for {59 - n} of 59 segments"


def info_line(info: dict[str, Any]) -> str:
    """``info`` as the CLI's schema (``cli/report.py``): ``lost_pct`` as everywhere else, per
    avatar data as objects, MCAP metadata (stored as text) as numbers and objects."""
    from .report import json_line, normalize

    body = dict(info)
    if "lost_percent" in body:  # CSV: the shared key names
        body["lost_pct"] = body.pop("lost_percent_all")
        body["lost_pct_by_segment"] = body.pop("lost_percent")
    if isinstance(body.get("per_avatar"), dict):  # MCAP: frames per avatar, as objects
        body["per_avatar"] = {
            a: v if isinstance(v, dict) else {"frames": int(v)}
            for a, v in body["per_avatar"].items()
        }
        rates = body.pop("rate_hz", None) if isinstance(body.get("rate_hz"), dict) else None
        for a, rate in (rates or {}).items():  # an MCAP's rate per avatar goes with its avatar
            body["per_avatar"].setdefault(str(a), {})["rate_hz"] = rate
    for key in ("session", "summary"):
        if isinstance(body.get(key), dict):
            body[key] = normalize(body[key], text=True)
    return json_line("info", "info", body)


def _integrity(i: dict[str, Any]) -> str:
    chunks = (
        f"{i['chunks']} chunks ({', '.join(i['compression'])}), {i['chunks_with_crc']} with CRC"
        if i["chunks"]
        else "unchunked"
    )
    return f"{chunks}; data section CRC {i['data_crc']}; summary CRC {i['summary_crc']}"


def format_info(info: dict[str, Any]) -> str:
    """The human summary: a few labelled lines, then Lost per segment in three columns."""
    lines = [info["path"]]

    def row(label: str, value: str) -> None:
        lines.append(f"  {label:<10} {value}")

    row("skeleton", info["skeleton"])
    frames = f"{info['frames']}"
    if info["frames"]:
        frames += f" (Frame-No {info['first_frame']} .. {info['last_frame']}"
        frames += ")" if info["has_frame_column"] else ", row numbers: no Frame-No column)"
    if info["declared_frames"] is not None and info["declared_frames"] != info["frames"]:
        frames += f"; the first line declares {info['declared_frames']}"
    row("frames", frames)
    if info.get("torn_last_row"):
        row("note", "the last row was cut short (writer killed?) and is not counted")
    if info.get("stream_cut"):
        row("note", "the gzip stream is cut short (writer killed?): every whole row is counted")
    if _positions(info):
        row("positions", _positions(info))
    if info["rate_hz"] is None:
        row("rate", "unknown (the CSV stores none; give --rate HZ)")
        row("duration", "unknown")
    else:
        row("rate", f"{info['rate_hz']:g} Hz (from the {info['rate_source']})")
        row("duration", f"{info['duration_s']:.3f} s" if info["duration_s"] is not None else "-")
    if info["gaps"]:
        shown = ", ".join(f"{a}->{b}" for a, b in info["gap_list"][:5])
        more = " ..." if info["gaps"] > 5 else ""
        row("gaps", f"{info['gaps']} ({info['missing_frames']} frames missing): {shown}{more}")
    else:
        row("gaps", "none")
    if info["out_of_order"]:
        row("order", f"{info.get('reordered', 0)} late (reordered), "
            f"{info.get('duplicates', 0)} duplicated, {info.get('restarts', 0)} restarts")
    if info["lost_percent_all"] is None:
        row("Lost", "unknown in every frame (empty Lost fields)")
        return "\n".join(lines)
    lost = f"{info['lost_percent_all']:.2f} % of segment-frames"
    if info["lost_unknown_frames"]:
        lost += f"; {info['lost_unknown_frames']} frames with unknown Lost"
    row("Lost", lost + "; per segment (%):")
    cells = [
        f"{name:<18}{'-' if pct is None else f'{pct:.1f}':>6}"
        for name, pct in info["lost_percent"].items()
    ]
    per_col = -(-len(cells) // 3)
    for r in range(per_col):
        lines.append("    " + "   ".join(cells[r::per_col]).rstrip())
    return "\n".join(lines)

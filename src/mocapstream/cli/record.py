"""``mocapstream record``: receive (UDP, TCP or ZeroMQ) and write CSV or MCAP until stopped."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from typing import Any

HELP = "Record a live stream to CSV (a file per avatar) or MCAP until Ctrl-C, --frames, --duration."


def host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT``, ``:PORT`` or ``PORT`` for all interfaces) for argparse."""
    from ._common import host_port_type

    return host_port_type()(text)


def add_source_arguments(parser: argparse.ArgumentParser, *, zmq: bool) -> None:
    src = parser.add_mutually_exclusive_group()
    src.add_argument(
        "--udp", type=host_port, metavar="HOST:PORT", help="listen for UDP (default 0.0.0.0:7012)"
    )
    src.add_argument("--tcp", type=host_port, metavar="HOST:PORT", help="connect to a TCP server")
    if zmq:
        src.add_argument("--zmq", metavar="URL", help="subscribe to a mocapstream publisher")
    parser.add_argument(
        "--format",
        default="calc",
        choices=["calc", "calc-legacy", "bvh", "bvh-legacy", "bvh-string"],
        help="wire format (default calc)",
    )
    parser.add_argument(
        "--skeleton",
        default="axis-studio",
        choices=["axis-studio", "legacy"],
        help="segment order the sender uses (default axis-studio)",
    )
    parser.add_argument(
        "--rotation-order",
        default="YXZ",
        help="Euler order of a BVH broadcast (default YXZ); BVH poses become records by "
        "forward kinematics",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_source_arguments(parser, zmq=True)
    parser.add_argument(
        "--out", required=True, metavar="PATH", help="output file: .csv, .csv.gz or .mcap"
    )
    parser.add_argument("--frames", type=int, metavar="N", help="stop after N frames")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    parser.add_argument("--overwrite", action="store_true", help="replace existing output")
    parser.add_argument("--json", action="store_true", help="print the final summary as JSON")
    parser.add_argument(
        "--flush-interval",
        type=float,
        default=0.5,
        metavar="S",
        help="flush to the OS at least every S seconds (default 0.5, at most 1)",
    )
    parser.add_argument(
        "--compression",
        choices=("none", "zstd", "lz4"),
        default="none",
        help="MCAP chunk compression (default none); chunks close at every flush",
    )


def receiver_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """``Receiver`` options from the source arguments."""
    kwargs: dict[str, Any] = {
        "format": args.format,
        "skeleton": args.skeleton,
        "rotation_order": args.rotation_order,
    }
    if args.tcp:
        kwargs["tcp"] = args.tcp
    else:
        kwargs["udp"] = args.udp or ("0.0.0.0", 7012)
    return kwargs


def source_label(args: argparse.Namespace) -> str:
    if getattr(args, "zmq", None):
        return args.zmq
    if args.tcp:
        return f"tcp://{args.tcp[0]}:{args.tcp[1]}"
    host, port = args.udp or ("0.0.0.0", 7012)
    return f"udp://{host}:{port}"


def install_stop_signals(stop: Any) -> None:
    """Ctrl-C and SIGTERM set ``stop`` (an asyncio.Event): the recording ends cleanly."""
    import asyncio
    import signal

    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):  # pragma: no cover - Windows
            signal.signal(sig, lambda *_: loop.call_soon_threadsafe(stop.set))


async def _main(args: argparse.Namespace) -> int:
    import asyncio

    from mocapstream import __version__
    from mocapstream.capture.recorder import (
        open_sink,
        output_format,
        record,
        source_names,
        source_summary,
    )

    try:
        kind = output_format(args.out)
    except ValueError as exc:
        print(f"mocapstream record: {exc}", file=sys.stderr)
        return 2
    if args.compression != "none" and kind != "mcap":
        print("mocapstream record: --compression applies to .mcap output", file=sys.stderr)
        return 2
    if args.flush_interval <= 0 or args.flush_interval > 1.0:
        print("mocapstream record: --flush-interval must be in (0, 1] s", file=sys.stderr)
        return 2
    label = source_label(args)
    session = {
        "source": label,
        "wire_format": "mocapstream-zmq" if getattr(args, "zmq", None) else args.format,
        "skeleton": args.skeleton,
        "software": f"mocapstream {__version__}",
        **(
            {"records_from": f"BVH poses by forward kinematics ({args.rotation_order})"}
            if args.format.startswith("bvh") and not getattr(args, "zmq", None)
            else {}
        ),
        "command": " ".join(sys.argv[1:]) or "record",
    }
    stop = asyncio.Event()
    install_stop_signals(stop)

    stats_of: list[Any] = [dict]  # the source's stats(), once it exists
    try:
        sink = open_sink(
            args.out,
            overwrite=args.overwrite,
            metadata=session,
            names=lambda: source_names(stats_of[0]()),
            skeleton=args.skeleton,
            compression=args.compression,
        )
    except FileExistsError as exc:
        print(f"mocapstream record: {exc}", file=sys.stderr)
        return 2

    async def go(source: Any, stats: Any) -> dict:
        stats_of[0] = stats
        print(f"mocapstream record: {label} -> {args.out}", file=sys.stderr, flush=True)
        return await record(
            source,
            sink,
            frames=args.frames,
            duration=args.duration,
            stop=stop,
            flush_interval=args.flush_interval,
            summary_extra=lambda: source_summary(stats()),
        )

    try:
        if getattr(args, "zmq", None):
            from mocapstream.zmq import subscribe

            async with subscribe(args.zmq) as sub:
                summary = await go(sub, sub.stats)
        else:
            from mocapstream import Receiver
            from mocapstream.capture.pose_records import FrameRecords

            rx = Receiver(**receiver_kwargs(args))
            # subscribed before the socket opens: the recording starts with the first frame
            sub = FrameRecords(
                rx.subscribe(policy="block"),
                skeleton=args.skeleton,
                rotation_order=args.rotation_order,
            )
            async with rx:
                summary = await go(sub, rx.stats)
    except BaseException:
        if stats_of[0] is dict:  # never started: remove the empty capture again
            sink.close({"frames_written": 0, "stop_reason": "failed to start"})
            for path in {*sink.files().values(), str(getattr(sink, "path", ""))} - {""}:
                with contextlib.suppress(OSError):
                    os.unlink(path)
        raise
    summary = {"out": args.out, "format": kind, "source": label, **summary}
    if args.json:
        print(json.dumps(summary), flush=True)
    else:
        print(_human(summary), file=sys.stderr)
    return 1 if summary.get("skipped_by_receiver") else 0


def _human(s: dict) -> str:
    lines = [
        f"recorded {s['frames_written']} frames to {s['out']} in {s['duration_s']} s "
        f"({s['stop_reason']}); gaps {s.get('gaps', 0)}, malformed {s.get('malformed', 0)}"
        + (f", LOST {s['skipped_by_receiver']} (disk too slow)" if s["skipped_by_receiver"] else "")
    ]
    for a, p in s["per_avatar"].items():
        name = f" {p['name']!r}" if p.get("name") else ""
        lines.append(
            f"  avatar {a}{name}: {p.get('frames', 0)} frames, gaps {p.get('gaps', 0)}"
            + (f" -> {p['file']}" if p.get("file") else "")
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from mocapstream.errors import MocapstreamError
    from mocapstream.live import run as run_loop

    try:
        return run_loop(_main(args))
    except MocapstreamError as exc:  # the writer failed (disk full, ...)
        print(f"mocapstream record: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # the source: address in use, cannot resolve, ...
        print(
            f"mocapstream record: cannot receive from {source_label(args)}: {exc}", file=sys.stderr
        )
        return 2

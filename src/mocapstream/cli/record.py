"""``mocapstream record``: receive (UDP, TCP or ZeroMQ) and write CSV or MCAP until stopped."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from .contract import (
    host_port,
    non_negative_float,
    positive_float,
    positive_int,
    rotation_order,
)

HELP = "Record a live stream to CSV (a file per avatar) or MCAP until Ctrl-C, --frames, --duration."

LIVE = True  # Ctrl-C / SIGTERM end the recording cleanly (status 0)


SKELETON_HELP = (
    "segment order the sender uses (default: the format's own: legacy for Axis Neuron's "
    "bvh-legacy, bvh-string and calc-legacy, axis-studio otherwise)"
)


def _formats() -> dict:
    from ..codecs import FORMATS  # the codec registry: the formats and their facts

    return FORMATS


def resolve_skeleton(args: argparse.Namespace) -> None:
    """``args.skeleton`` None becomes the format's own (``codecs.registry.skeleton_for``)."""
    from mocapstream.codecs.registry import skeleton_for

    args.skeleton = skeleton_for(args.format, args.skeleton).name


def add_lsl_argument(group: Any) -> None:
    """``--lsl NAME_OR_QUERY``: an LSL MoCap stream as the source (``mocapstream.lsl.inlet``)."""
    group.add_argument("--lsl", metavar="NAME_OR_QUERY",
                       help="take an LSL MoCap stream (a stream name or source_id, or a liblsl "
                       "query such as \"type='MoCap' and hostname='lab1'\"); its desc says "
                       "what it carries, so --format and --skeleton do not apply; needs "
                       "mocapstream[lsl]")


def add_source_arguments(parser: argparse.ArgumentParser, *, zmq: bool, lsl: bool = False) -> None:
    src = parser.add_mutually_exclusive_group()
    src.add_argument(
        "--udp", type=host_port(), metavar="HOST:PORT", help="listen for UDP (default 0.0.0.0:7012)"
    )
    src.add_argument("--tcp", type=host_port(default_host="127.0.0.1", destination=True),
                     metavar="HOST:PORT", help="connect to a TCP server")
    if zmq:
        from .contract import zmq_url

        src.add_argument("--zmq", metavar="URL", type=zmq_url(bind=False),
                         help="subscribe to a mocapstream publisher (tcp://HOST:PORT)")
        from ._common import add_curve_client_arguments

        add_curve_client_arguments(parser)
    if lsl:
        add_lsl_argument(src)
    parser.add_argument(
        "--format",
        default="calc",
        choices=list(_formats()),
        help="wire format (default calc)",
    )
    parser.add_argument(
        "--skeleton",
        default=None,
        choices=["axis-studio", "legacy"],
        help=SKELETON_HELP,
    )
    parser.add_argument(
        "--rotation-order",
        default="YXZ",
        type=rotation_order,
        help="Euler order of a BVH broadcast (default YXZ); BVH poses become records by "
        "forward kinematics",
    )
    add_max_avatars_argument(parser)
    add_allow_from_argument(parser)


def add_allow_from_argument(parser: argparse.ArgumentParser) -> None:
    """``--allow-from HOST[,HOST...]``: the UDP receiver's sender filter."""
    parser.add_argument(
        "--allow-from", action="append", metavar="HOST[,HOST...]",
        help="UDP: take datagrams only from these senders: IP addresses, networks "
        "(10.0.0.0/24) or host names (resolved at start); repeatable; the rest are dropped, "
        "counted and the first from each sender logged (a filter on the claimed address, not "
        "authentication)",
    )


def udp_sender_filter(args: argparse.Namespace) -> Any:
    """``--allow-from`` as the receiver's ``SourceFilter`` (None without it), made once and
    kept on ``args``; a usage error beside a source that is not UDP, or for an entry that is no
    address, network or resolvable name."""
    if hasattr(args, "sender_filter"):
        return args.sender_filter
    entries = getattr(args, "allow_from", None)
    args.sender_filter = None
    if not entries:
        return None
    from .contract import UsageError

    other = next((f"--{k}" for k in ("tcp", "zmq", "lsl") if getattr(args, k, None)), None)
    if other is not None:
        raise UsageError(
            f"--allow-from filters UDP senders; it does not apply to {other}",
            "a ZeroMQ publisher picks its subscribers itself: 'mocapstream publish --allow' or "
            "CURVE keys" if other == "--zmq" else None,
        )
    from ..live.source_filter import SourceFilter

    try:
        args.sender_filter = SourceFilter(entries)
    except ValueError as exc:
        raise UsageError(str(exc), "give IP addresses, networks such as 10.0.0.0/24, or host "
                         "names that resolve") from None
    return args.sender_filter


def add_max_avatars_argument(parser: argparse.ArgumentParser) -> None:
    """``--max-avatars N``: the receiver's cap on avatar streams (``Receiver(max_avatars=)``;
    None keeps the receiver's default, so building the parser imports nothing heavy)."""
    parser.add_argument(
        "--max-avatars",
        type=positive_int,
        default=None,
        metavar="N",
        help="UDP/TCP: keep at most N avatar streams (default 16); frames of further avatar "
        "indices are counted as malformed 'avatar-limit'",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_source_arguments(parser, zmq=True, lsl=True)
    parser.add_argument(
        "--out",
        metavar="PATH",
        help="output file: .csv, .csv.gz or .mcap (default mocapstream-YYYYMMDD-HHMMSS.mcap "
        "in the current directory)",
    )

    parser.add_argument("--frames", type=positive_int, metavar="N", help="stop after N frames")
    parser.add_argument("--duration", type=positive_float, metavar="S",
                        help="stop after S seconds")
    parser.add_argument("--overwrite", action="store_true", help="replace existing output")
    parser.add_argument("--json", action="store_true", help="print the final summary as JSON")
    parser.add_argument(
        "--flush-interval",
        type=positive_float,
        default=0.5,
        metavar="S",
        help="flush to the OS at least every S seconds (default 0.5, at most 1)",
    )
    parser.add_argument(
        "--split-duration",
        type=positive_float,
        metavar="S",
        help="start a new file every S seconds of receive time (take_0001.mcap, take_0002...)",
    )
    parser.add_argument(
        "--split-size",
        type=positive_float,
        metavar="MB",
        help="start a new file once the current one holds MB megabytes (10^6 bytes)",
    )
    parser.add_argument(
        "--progress-interval",
        type=non_negative_float,
        default=5.0,
        metavar="S",
        help="off a terminal, a progress line on stderr every S seconds (default 5; 0: no "
        "progress line, on a terminal either)",
    )
    parser.add_argument(
        "--compression",
        choices=("none", "zstd", "lz4"),
        default="none",
        help="MCAP chunk compression (default none); chunks close at every flush",
    )
    parser.add_argument(
        "--foxglove",
        action="store_true",
        help="MCAP output: also write each avatar's Foxglove channels (/avatar/<i>/tf, "
        "/avatar/<i>/skeleton) next to the lossless one (needs the foxglove extra)",
    )


def receiver_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """``Receiver`` options from the source arguments."""
    kwargs: dict[str, Any] = {
        "format": args.format,
        "skeleton": args.skeleton,
        "rotation_order": args.rotation_order,
    }
    if getattr(args, "max_avatars", None) is not None:
        kwargs["max_avatars"] = args.max_avatars
    if args.tcp:
        kwargs["tcp"] = args.tcp
    else:
        kwargs["udp"] = args.udp or ("0.0.0.0", 7012)
    sender_filter = udp_sender_filter(args)
    if sender_filter is not None:
        kwargs["sources"] = sender_filter
    return kwargs


def source_label(args: argparse.Namespace) -> str:
    if getattr(args, "zmq", None):
        return args.zmq
    if getattr(args, "lsl", None):
        return f"lsl:{args.lsl}"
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
    from mocapstream.capture.output_files import OutputError, check_output
    from mocapstream.capture.recorder import (
        open_sink,
        record,
        source_names,
        source_summary,
    )
    from mocapstream.capture.split import default_name, existing_parts, part_path

    resolve_skeleton(args)
    from ._common import curve_client_kwargs

    curve = curve_client_kwargs(args)  # a half-given pair is a usage error before anything
    udp_sender_filter(args)  # and so is --allow-from beside another source
    split = args.split_duration is not None or args.split_size is not None
    if args.out is None:
        args.out = str(default_name(".", ".mcap", split=split))
    from mocapstream.capture.kinds import CaptureError, capture_kind

    from .contract import UsageError

    try:
        kind = capture_kind(args.out, writable=True, what="output format")
    except CaptureError as exc:
        raise UsageError(f"--out {exc}") from None
    if not kind.live:  # a recording must be readable while it runs and after a kill
        raise UsageError(f"--out {args.out}: a {kind.title} file is readable only once "
                         "complete; record writes .mcap, .csv or .csv.gz",
                         f"record to .mcap, then: mocapstream convert take.mcap {args.out}")
    # before the source opens: an output we cannot write is said first, naming it (an existing
    # file is a usage error, FileExistsError; a directory that is not there a failure)
    if split:
        check_output(part_path(args.out, 1), overwrite=args.overwrite)
        taken = existing_parts(args.out)
        if taken and not args.overwrite:
            raise FileExistsError(f"{taken[0]} exists (pass --overwrite to replace it)")
    else:
        check_output(args.out, overwrite=args.overwrite)
    if args.compression != "none" and "compression" not in kind.write_options:
        raise UsageError("--compression applies to .mcap output", "drop it or record to .mcap")
    if args.foxglove:
        if "foxglove" not in kind.write_options:
            raise UsageError("--foxglove applies to .mcap output", "drop it or record to .mcap")
        from mocapstream.capture.mcap_scene import scene_schemas

        scene_schemas("record --foxglove")  # the extra, before the source opens (exit 1)
    if args.flush_interval <= 0 or args.flush_interval > 1.0:
        raise UsageError(f"--flush-interval must be in (0, 1] s, got {args.flush_interval:g}")
    label = source_label(args)
    session = {
        "source": label,
        "wire_format": "mocapstream-zmq" if getattr(args, "zmq", None) else (
            "lsl" if getattr(args, "lsl", None) else args.format),
        "skeleton": args.skeleton,
        "software": f"mocapstream {__version__}",
        **(
            {"records_from": f"BVH poses by forward kinematics ({args.rotation_order})"}
            if _formats()[args.format].poses and not getattr(args, "zmq", None)
            and not getattr(args, "lsl", None)
            else {}
        ),
        "command": " ".join(sys.argv[1:]) or "record",
    }
    stop = asyncio.Event()
    install_stop_signals(stop)

    async def go(source: Any, stats: Any) -> dict:
        # The source is open (a socket bound, a subscription connected): only now may an
        # existing file be replaced. Frames that arrived meanwhile wait in the subscription.
        try:
            sink = open_sink(
                args.out,
                overwrite=args.overwrite,
                metadata=session,
                names=lambda: source_names(stats()),
                skeleton=args.skeleton,
                compression=args.compression,
                foxglove=args.foxglove,
                split_duration=args.split_duration,
                split_size=None if args.split_size is None else int(args.split_size * 1e6),
            )
        except OSError as exc:
            raise OutputError(f"{args.out}: cannot write ({exc.strerror or exc})") from exc
        shown = f"{part_path(args.out, 1)}, ..." if split else args.out
        print(f"mocapstream record: {label} -> {shown}", file=sys.stderr, flush=True)
        from .notices import Notices, watch

        watcher = watch(Notices("record", label, wire_format=args.format), stats)
        progress = RecordProgress(sys.stderr, sink, stats, interval=args.progress_interval)
        try:
            return await record(
                source,
                sink,
                frames=args.frames,
                duration=args.duration,
                stop=stop,
                flush_interval=args.flush_interval,
                summary_extra=lambda: source_summary(stats()),
                on_progress=progress.update if progress.line.enabled else None,
            )
        finally:
            watcher.cancel()
            progress.line.close()

    if getattr(args, "zmq", None):
        from mocapstream.zmq import subscribe

        async with subscribe(args.zmq, **curve) as sub:
            summary = await go(sub, sub.stats)
    elif getattr(args, "lsl", None):  # an LSL stream instead of a receiver (docs/LSL.md)
        from mocapstream.lsl.inlet import Inlet

        async with Inlet(args.lsl) as inlet:
            # the stream's skeleton, from its desc: the session says it, the sink writes it
            args.skeleton = session["skeleton"] = inlet.layout.skeleton.name
            summary = await go(inlet, inlet.stats)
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
        try:
            try:
                await rx.start()
            except OSError as exc:  # address in use, cannot resolve, ...: nothing was written
                from .contract import describe

                raise SourceError(f"cannot receive from {label}: {describe(exc)[1]}") from exc
            summary = await go(sub, rx.stats)
        finally:
            await rx.close()
    summary = {"out": args.out, "format": kind.name, "source": label, **summary}
    losses = ("gaps", "kernel_drops", "skipped_by_receiver", "dropped_by_zeromq")
    summary["complete"] = not any(summary.get(k) for k in losses)
    if args.json:
        from .report import json_line

        body = {**summary, "frames": summary["frames_written"],
                "malformed": summary.get("malformed_by_kind", {}),
                "malformed_total": summary.get("malformed", 0)}
        body.pop("malformed_by_kind", None)
        print(json_line("record", "summary", body), end="", flush=True)
    else:
        print(_human(summary), file=sys.stderr)
    return 1 if summary.get("skipped_by_receiver") else 0


class RecordProgress:
    """``record``'s progress line: frames written, rate, gaps, the file being written."""

    def __init__(self, stream: Any, sink: Any, stats: Any, *, interval: float) -> None:
        from mocapstream.live.progress import ProgressLine, RateMeter

        tty = stream.isatty()
        self.line = ProgressLine(stream, tty=tty, interval=interval)
        if not interval:
            self.line.enabled = False
        self.rate = RateMeter()
        self.sink = sink
        self.stats = stats
        self.frames = 0

    def update(self, state: dict) -> None:
        self.frames = int(state["frames"])
        rate = self.rate.add(self.frames)
        self.line.update(lambda: self.text(rate, state.get("queued", 0)))

    def text(self, rate: float | None, queued: int = 0) -> str:
        from mocapstream.capture.recorder import source_summary

        gaps = source_summary(self.stats()).get("gaps", 0) or 0
        parts = [
            f"recording: {self.frames:,} frames",
            "-" if rate is None else f"{rate:,.1f} frames/s",
            f"gaps {gaps:,}",
        ]
        if queued:
            parts.append(f"{queued:,} queued for disk")
        current = getattr(self.sink, "current", None)
        if current is not None:
            parts.append(f"file {getattr(self.sink, 'parts', 1)}: {current}")
        return "  ".join(parts)


class SourceError(Exception):
    """The source could not be opened; the output was not touched."""


def _human(s: dict) -> str:
    files = s.get("files") or []
    where = s["out"] if len(files) <= 1 else f"{len(files)} files"
    lines = [
        f"recorded {s['frames_written']} frames to {where} in {s['duration_s']} s "
        f"({s['stop_reason']}); gaps {s.get('gaps', 0)}, malformed {s.get('malformed', 0)}"
        + (f", LOST {s['skipped_by_receiver']} (disk too slow)" if s["skipped_by_receiver"] else "")
    ]
    for a, p in s["per_avatar"].items():
        name = f" {p['name']!r}" if p.get("name") else ""
        lines.append(
            f"  avatar {a}{name}: {p.get('frames', 0)} frames, gaps {p.get('gaps', 0)}"
            + (f" -> {p['file']}" if p.get("file") else "")
        )
    if len(files) > 1:
        lines.extend(f"  {f['path']}: {f['frames']} frames" for f in files)
    lines.extend(loss_words(s))
    return "\n".join(lines)


def loss_words(s: dict) -> list[str]:
    """What was lost before (or by) the recorder, in words: numbers alone are easy to miss."""
    out = []
    gaps = int(s.get("gaps") or 0)
    drops = int(s.get("kernel_drops") or 0)
    if gaps:
        where = "lost on the way or never sent"
        if drops:
            where = (
                f"the kernel dropped {drops:,} datagrams because the socket's receive buffer "
                "was full: the receiving machine did not keep up"
            )
        out.append(
            f"INCOMPLETE: {gaps:,} frames never reached the recorder (gaps in the sender's frame "
            f"numbers; {where}). The file holds every frame that arrived."
        )
    elif drops:  # no gap seen: the datagrams lost were the last ones, or not frames at all
        out.append(
            f"INCOMPLETE: the kernel dropped {drops:,} datagrams because the socket's receive "
            "buffer was full (no gap in the frame numbers shows them: the last ones sent?)."
        )
    zmq_dropped = int(s.get("dropped_by_zeromq") or 0)
    if zmq_dropped:
        out.append(
            f"INCOMPLETE: the ZeroMQ publisher dropped {zmq_dropped:,} frames for this "
            "subscriber (it fell behind the high-water mark)."
        )
    skipped = int(s.get("skipped_by_receiver") or 0)
    if skipped:
        out.append(
            f"INCOMPLETE: {skipped:,} frames arrived but the disk did not keep up and the receiver "
            "had to skip them."
        )
    return out


def run(args: argparse.Namespace) -> int:
    from mocapstream.live import run as run_loop

    from .contract import Failure, describe

    if getattr(args, "lsl", None):  # before anything opens: a missing extra is a one-line hint
        from mocapstream.lsl._pylsl import load

        load("record --lsl")
    try:
        return run_loop(_main(args))
    except SourceError as exc:  # nothing was recorded
        raise Failure(str(exc)) from None
    except OSError as exc:  # the ZeroMQ source, or anything else the OS refused
        if isinstance(exc, FileExistsError):
            raise
        raise Failure(f"cannot receive from {source_label(args)}: {describe(exc)[1]}") from None

"""``mocapstream replay``: stream captures as Axis Studio would broadcast them (UDP or TCP)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

HELP = ("Stream captures (CSV, MCAP, Parquet, BVH) as Axis Studio would: UDP target or TCP "
        "server.")

DEFAULT_FIXTURE = "walk-60hz.csv.gz"

LIVE = True  # Ctrl-C / SIGTERM stop the stream; the summary says what went out (status 0)

#: ReplayServer keywords -> this command's options (its messages name the options)
OPTIONS = {"fps": "--fps", "speed": "--speed", "frames": "--frames", "duration": "--duration",
           "restart_every": "--restart-every", "start": "--start", "loop_frames": "--loop-frames",
           "wait_for_clients": "--wait-clients", "skip_damaged": "--skip-damaged",
           "tcp_listen": "--tcp-listen"}


def probability(text: str) -> float:
    try:
        p = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a probability, got {text!r}") from None
    if not 0.0 <= p <= 1.0:
        raise argparse.ArgumentTypeError(f"a probability is between 0 and 1, got {text}")
    return p


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..codecs import FORMATS
    from .contract import (
        host_port,
        non_negative_float,
        non_negative_int,
        positive_float,
        positive_int,
        rotation_order,
    )

    parser.add_argument(
        "captures", nargs="*", metavar="CAPTURE",
        help="CSV / .csv.gz / MCAP / BVH files; several go out as one avatar each "
        f"(default: the bundled {DEFAULT_FIXTURE})",
    )
    to = parser.add_mutually_exclusive_group()
    to.add_argument("--udp", type=host_port(default_host="127.0.0.1", destination=True),
                    metavar="HOST:PORT", help="send UDP datagrams there (default 127.0.0.1:7012)")
    to.add_argument("--tcp-listen", type=host_port(), metavar="HOST:PORT",
                    help="serve TCP clients on this address (port 0: any free port)")
    parser.add_argument("--format", default="calc", choices=list(FORMATS),
                        help=f"{', '.join(FORMATS)} (default calc)")
    parser.add_argument("--skeleton", default=None, choices=("axis-studio", "legacy"),
                        help="segment order that goes out (default: a BVH file's own, else the "
                        "format's: legacy for bvh-legacy, bvh-string, calc-legacy, axis-studio "
                        "otherwise); one that contradicts a BVH file is refused")
    parser.add_argument("--rotation-order", default=None, metavar="ORDER", type=rotation_order,
                        help="Euler order of BVH from CSV/MCAP captures (default YXZ; a BVH file "
                        "goes out in its own, and a contradicting order is refused)")
    pace = parser.add_argument_group("pacing")
    pace.add_argument("--fps", type=positive_float, metavar="N",
                      help="frames per second (default: the capture's rate, else 60)")
    pace.add_argument("--speed", type=positive_float, default=1.0, metavar="X",
                      help="speed factor (default 1)")
    pace.add_argument("--max", action="store_true", dest="max_speed",
                      help="as fast as possible")
    pace.add_argument("--loop", action="store_true", help="start again at the end")
    pace.add_argument("--loop-frames", choices=("continue", "restart"), default="continue",
                      help="frame numbers on a loop: keep increasing (default) or restart as "
                      "a repeated playback does")
    where = pace.add_mutually_exclusive_group()
    where.add_argument("--start", type=non_negative_int, metavar="FRAME",
                       help="first frame number to send")
    where.add_argument("--start-time", type=non_negative_float, metavar="S",
                       help="start at the first frame S seconds or more into each capture (by "
                       "its receive times, else by position at its rate)")
    pace.add_argument("--frames", type=positive_int, metavar="N",
                      help="stop after N frames per avatar")
    pace.add_argument("--duration", type=positive_float, metavar="S",
                      help="stop after S seconds")
    pace.add_argument("--wait-clients", type=non_negative_int, default=0, metavar="N",
                      help="with --tcp-listen: start once N clients are connected")
    parser.add_argument("--record-dir", metavar="DIR",
                        help="with --tcp-listen: StartRecored from any client records what the "
                        "replay streams to DIR/<TakeName>.mcap until StopRecored from any client "
                        "or the replay's end (default: recording is refused)")
    faults = parser.add_argument_group("fault injection (per packet, seeded)")
    for name, what in (("drop", "drop"), ("duplicate", "send twice"),
                       ("reorder", "send after the next one"), ("truncate", "cut short"),
                       ("corrupt", "damage (start token overwritten)")):
        faults.add_argument(f"--{name}", type=probability, default=0.0, metavar="P",
                            help=f"fraction of packets to {what}")
    faults.add_argument("--restart-every", type=positive_int, metavar="N",
                        help="restart the frame counter at 0 every N frames (N >= 2)")
    faults.add_argument("--seed", type=int, default=0, metavar="S", help="fault seed (default 0)")
    parser.add_argument("--json", action="store_true",
                        help="print the final summary as one JSON object")
    parser.add_argument("--quiet", action="store_true", help="no progress line on stderr")
    parser.add_argument("--progress-interval", type=positive_float, metavar="S",
                        help="off a terminal too, a progress line on stderr every S seconds")
    parser.add_argument("--skip-damaged", action="store_true",
                        help="MCAP: skip damaged chunks (counted and reported) instead of stopping")


def _err(msg: str) -> None:
    print(f"mocapstream replay: {msg}", file=sys.stderr)


def _target(srv: Any) -> str:
    parts = []
    if srv.udp_target is not None:
        parts.append(f"udp {srv.udp_target[0]}:{srv.udp_target[1]}")
    if srv.tcp_address is not None:
        parts.append(f"tcp clients on {srv.tcp_address[0]}:{srv.tcp_address[1]}")
    return " and ".join(parts)


def format_summary(s: dict) -> str:
    """Human-readable summary lines (the dict itself with --json)."""
    j = s["jitter"]
    lines = [
        f"frames {s['frames']} played, {s['frames_sent']} sent intact, "
        f"{s['packets_sent']} packets ({s['bytes_sent']} bytes), {s['performers']} performer(s)"
        + (f", {s['loops']} loop(s)" if s["loops"] else ""),
        f"rate {s['rate_hz']:g} Hz ({s['rate_origin']}) x {s['speed']:g}"
        + (" (max speed)" if s["max_speed"] else "")
        + (f", achieved {s['send_rate_hz']:g} frames/s" if s["send_rate_hz"] else "")
        + (f" over {s['duration_s']:.3f} s" if s["duration_s"] else ""),
    ]
    if j["count"] and not s["max_speed"]:
        lines.append(f"send jitter p50 {j['p50_us']:g} us, p99 {j['p99_us']:g} us, "
                     f"max {j['max_us']:g} us; drift at end {j['drift_us']:g} us")
    injected = {k: v for k, v in s["faults"].items() if v}
    if injected:
        lines.append(f"faults injected (seed {s['seed']}): "
                     + ", ".join(f"{k} {v}" for k, v in injected.items()))
    expected = s.get("expected") or {}
    if any(expected.values()):
        lines.append("a receiver should count: "
                     + ", ".join(f"{k} {v}" for k, v in expected.items()))
    if "tcp" in s:
        t = s["tcp"]
        dropped = sum(c["dropped"] for c in t["clients"])
        lines.append(f"tcp: {t['clients_total']} client(s) served, {dropped} packets dropped "
                     "for clients that lagged")
        for take in (t.get("commands") or {}).get("takes", []):
            lines.append(f"take {take['take']}: {take['frames']} frames to {take['path']} "
                         f"({take['ended']})"
                         + (f", {take['dropped']} dropped: the writer fell behind"
                            if take["dropped"] else "")
                         + (f", error: {take['error']}" if take["error"] else ""))
    if "udp" in s and s["udp"]["send_errors"]:
        lines.append(f"udp: {s['udp']['send_errors']} send errors")
    from ..codecs import FORMATS

    if FORMATS[s["format"]].poses:
        for a in s.get("sent_as") or []:
            lines.append(f"sent as: {a['capture']}: rotation order {a['rotation_order']} "
                         f"({a['rotation_order_origin']}), skeleton {a['skeleton']} "
                         f"({a['skeleton_origin']})")
    lines.append(f"ended: {s['ended']}")
    return "\n".join(lines)


def progress_line(s: dict) -> str:
    """One status line, refreshed in place on a terminal."""
    j = s["jitter"]
    parts = [f"sent {s['frames']} frames", f"{s['ticks']} ticks"]
    if s["send_rate_hz"]:
        parts.append(f"{s['send_rate_hz']:.1f} ticks/s")
    if j["p99_us"] is not None and not s["max_speed"]:
        parts.append(f"jitter p99 {j['p99_us']:g} us")
    if s["loops"]:
        parts.append(f"loops {s['loops']}")
    if "tcp" in s:
        parts.append(f"tcp clients {s['tcp']['clients_now']}")
    injected = sum(s["faults"].values())
    if injected:
        parts.append(f"faults {injected}")
    return "  ".join(parts)


def position_text(p: dict) -> str:
    """Where the replay is (``ReplayServer.progress()``): position, total and time left."""
    from ..live.progress import duration_text

    if p["total"]:
        pct = min(100.0, 100.0 * p["ticks"] / p["total"])
        return (f"{p['ticks']:,}/{p['total']:,} frames ({pct:.0f}%)  "
                f"{duration_text(p['position_s'])} of {duration_text(p['total_s'])}  "
                f"{duration_text(p['left_s'])} left")
    return f"{p['ticks']:,} frames  at {duration_text(p['position_s'])}"


async def _main(args: argparse.Namespace) -> int:
    import asyncio
    import signal

    from ..errors import MocapstreamError
    from ..live.progress import ProgressLine
    from ..replay import FaultConfig, ReplayServer
    from ..replay.server import StartTimeError
    from ..replay.sources import CaptureError, capture_kind
    from ..skeleton import get as get_skeleton
    from .contract import Failure, UsageError, check_readable, cli_words

    if args.wait_clients and not args.tcp_listen:
        raise UsageError("--wait-clients waits for TCP clients", "add --tcp-listen HOST:PORT")
    if args.record_dir is not None:
        if not args.record_dir:  # Path("") is the current directory: never by accident
            raise UsageError("--record-dir must not be empty", "give a directory ('.' for this "
                             "one)")
        if not args.tcp_listen:
            raise UsageError("--record-dir records takes TCP clients ask for",
                             "add --tcp-listen HOST:PORT")
        if not Path(args.record_dir).is_dir():
            raise UsageError(f"--record-dir {args.record_dir}: not a directory")
    captures = list(args.captures)
    for capture in captures:
        check_readable(capture)
        try:
            capture_kind(Path(capture))
        except CaptureError as exc:  # an unknown kind of file: the command line's mistake
            raise UsageError(str(exc)) from None
    if not captures:
        from ..fixtures import path as fixture_path

        captures = [fixture_path(DEFAULT_FIXTURE)]
    try:
        faults = FaultConfig(drop=args.drop, duplicate=args.duplicate, reorder=args.reorder,
                             truncate=args.truncate, corrupt=args.corrupt,
                             restart_every=args.restart_every, seed=args.seed)
        skeleton = None if args.skeleton is None else get_skeleton(args.skeleton)
        kwargs: dict[str, Any] = {}
        if args.tcp_listen is not None:
            kwargs["tcp_listen"] = args.tcp_listen
        else:
            kwargs["udp"] = args.udp or ("127.0.0.1", 7012)
        server = ReplayServer(
            captures, format=args.format, fps=args.fps, speed=args.speed,
            max_speed=args.max_speed, loop=args.loop, loop_frames=args.loop_frames,
            start=args.start, start_time=args.start_time, frames=args.frames,
            duration=args.duration, faults=faults,
            skeleton=skeleton, rotation_order=args.rotation_order,
            wait_for_clients=args.wait_clients,
            skip_damaged=args.skip_damaged, record_dir=args.record_dir, **kwargs,
        )
    except (ValueError, KeyError) as exc:
        from ..capture.bvh_file import BvhSettingsError

        if isinstance(exc, MocapstreamError) and not isinstance(exc, BvhSettingsError):
            raise  # a capture that cannot be read: a failure, said by main
        # an option the BVH file contradicts is the command line's mistake
        text = str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)
        raise UsageError(cli_words(text, OPTIONS)) from None

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):  # pragma: no cover - Windows
            pass
    error: BaseException | None = None
    try:
        async with server:
            if not args.captures and not args.quiet:  # once it could open: one line if not
                _err(f"no capture given: replaying the bundled {DEFAULT_FIXTURE}")
            for note in server.notes:
                if not args.quiet:
                    _err(cli_words(note, OPTIONS))
            if not args.quiet:
                _err(f"replaying {len(server.sources)} capture(s) as {args.format} to "
                     f"{_target(server)} at {server.rate_hz:g} Hz x {args.speed:g}"
                     + (" (max speed)" if args.max_speed else "")
                     + ("; Ctrl-C stops" if args.loop or sys.stderr.isatty() else ""))
            done = asyncio.ensure_future(server.wait_done())
            stopper = asyncio.ensure_future(stop.wait())
            # written by a thread: a stderr nobody reads never holds up the loop
            line = ProgressLine(sys.stderr, interval=args.progress_interval)
            line.enabled = line.enabled and not args.quiet

            def text() -> str:
                return position_text(server.progress()) + "  " + progress_line(server.summary())

            while not done.done() and not stopper.done():
                await asyncio.wait({done, stopper}, timeout=0.25 if line.enabled else None,
                                   return_when=asyncio.FIRST_COMPLETED)
                line.update(text)
            if line.enabled:
                await asyncio.to_thread(line.close, text() if line.tty else None)
            stopper.cancel()
            if done.done():
                try:
                    done.result()
                except (MocapstreamError, ValueError, OSError) as exc:
                    error = exc
            else:
                done.cancel()
    except StartTimeError as exc:  # a usage error: nothing was sent
        raise UsageError(str(exc).replace("start time", "--start-time", 1)) from None
    except (MocapstreamError, ValueError, OSError) as exc:
        raise Failure(cli_words(_with_hint(exc), OPTIONS)) from None
    summary = server.summary()
    if summary.get("notes"):  # the library's notes, in the command line's words
        summary["notes"] = [cli_words(n, OPTIONS) for n in summary["notes"]]
    if summary["frames"] == 0 and error is None and not stop.is_set():  # nothing to report
        if args.start is not None:
            raise UsageError(f"--start {args.start} is past the end of the capture: nothing "
                             "was sent", "give a frame number the capture holds (see "
                             "'mocapstream info CAPTURE')")
        raise Failure("the capture holds no frames: nothing was sent")
    if args.json:
        from .report import json_line

        print(json_line("replay", "summary", summary), end="")
    else:
        print(format_summary(summary), file=sys.stderr)  # human text on stderr
    damaged = summary.get("damaged")
    if damaged and damaged["parts"]:
        lost = damaged["messages_lost"]
        at = ", ".join(f"{p['path']} byte {p['offset']}" for p in damaged["parts"])
        _err(f"skipped {damaged['chunks']} damaged chunk(s) ({at}; "
             f"{'an unknown number of' if lost is None else lost} frames lost)")
    if error is not None:
        raise Failure(cli_words(_with_hint(error), OPTIONS))
    return 0


def _with_hint(exc: BaseException) -> str:
    """A damaged MCAP chunk's error names its offset; say how to read the rest anyway."""
    if getattr(exc, "skippable", False):
        return f"{exc}; --skip-damaged reads past it"
    return str(exc)


def run(args: argparse.Namespace) -> int:
    import asyncio

    return asyncio.run(_main(args))

"""``mocapstream listen``: receive a live stream and show what arrives, per avatar."""

from __future__ import annotations

import argparse

HELP = "Receive a live stream (UDP or TCP) and show per-avatar rate, gaps, Lost % and latency."

DEFAULT_UDP = "0.0.0.0:7012"

LIVE = True  # runs until stopped: Ctrl-C is a normal end


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..codecs import FORMATS
    from .contract import positive_float, positive_int, rotation_order

    src = parser.add_mutually_exclusive_group()
    src.add_argument(
        "--udp", metavar="HOST:PORT",
        help=f"listen for UDP datagrams (default {DEFAULT_UDP}; a multicast group address joins "
        "the group; [v6]:PORT for IPv6)",
    )
    src.add_argument(
        "--tcp", metavar="HOST:PORT",
        help="connect to a TCP server (Axis Studio's demos: port 7001); reconnects with backoff",
    )
    from .record import add_lsl_argument

    add_lsl_argument(src)
    parser.add_argument("--format", choices=list(FORMATS), default="calc",
                        help="wire format (default calc)")
    from .record import SKELETON_HELP

    parser.add_argument("--skeleton", choices=["axis-studio", "legacy"], default=None,
                        help=SKELETON_HELP)
    parser.add_argument("--rotation-order", default="YXZ", type=rotation_order,
                        help="Euler order of a BVH broadcast (default YXZ)")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON stats line per interval instead of the view")
    parser.add_argument("--duration", type=positive_float, metavar="S",
                        help="stop after S seconds")
    parser.add_argument("--frames", type=positive_int, metavar="N", help="stop after N frames")
    parser.add_argument("--interval", type=positive_float, default=1.0, metavar="S",
                        help="refresh interval (default 1 s)")
    parser.add_argument("--multicast-interface", metavar="IF",
                        help="interface for a multicast group (IPv4 address; IPv6 name/index)")
    parser.add_argument("--capacity", type=positive_int, default=4096,
                        help="ring frames per avatar (default 4096)")
    parser.add_argument("--rcvbuf", type=positive_int, default=8 << 20,
                        help="UDP receive buffer to ask for, bytes (default 8 MiB)")
    parser.add_argument("--idle-timeout", type=positive_float, default=5.0, metavar="S",
                        help="TCP: reconnect after S seconds without data (default 5)")
    from .record import add_allow_from_argument, add_max_avatars_argument

    add_max_avatars_argument(parser)
    add_allow_from_argument(parser)
    # its name before --allow-from, kept so that scripts written for it still run
    parser.add_argument("--source", action="append", dest="allow_from", metavar="HOST",
                        help=argparse.SUPPRESS)


async def _main(args: argparse.Namespace, udp, tcp) -> int:
    import asyncio
    import contextlib
    import signal
    import sys

    from ..live import Receiver
    from ..live.view import LiveView
    from ._common import report_output
    from .contract import Failure, UsageError
    from .record import udp_sender_filter

    try:
        rx = Receiver(
            udp=udp,
            tcp=tcp,
            format=args.format,
            skeleton=args.skeleton,
            capacity=args.capacity,
            rcvbuf=args.rcvbuf,
            sources=udp_sender_filter(args),
            multicast_interface=args.multicast_interface,
            rotation_order=args.rotation_order,
            idle_timeout=args.idle_timeout,
            **({} if args.max_avatars is None else {"max_avatars": args.max_avatars}),
        )
    except ValueError as exc:  # an option the receiver refuses (a bad --rotation-order, ...)
        raise UsageError(str(exc), "see 'mocapstream listen --help'") from None
    try:
        await rx.start()
    except OSError as exc:
        await rx.close()
        where = f"UDP {udp[0]}:{udp[1]}" if udp else f"TCP {tcp[0]}:{tcp[1]}"
        from .contract import describe

        raise Failure(f"cannot listen on {where}: {describe(exc)[1]}") from None
    rx.on_frame(lambda frames: None)  # delivery latency is measured at the callback
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    waiters = []
    if args.frames:
        waiters.append(asyncio.ensure_future(rx.wait_for_frames(args.frames)))
    # off the loop: a stdout nobody reads drops view lines, never frames; its reader gone: stop
    # human text on stderr, JSON lines (machine output) on stdout
    out = sys.stdout if args.json else sys.stderr
    from ._common import json_format

    view = LiveView(out, json_lines=args.json, title="mocapstream listen", background=True,
                    json_format=json_format("listen"),
                    on_broken=lambda: loop.call_soon_threadsafe(stop.set))
    from .notices import Notices

    where = f"udp://{udp[0]}:{udp[1]}" if udp else f"tcp://{tcp[0]}:{tcp[1]}"
    notices = Notices("listen", where, wire_format=args.format)
    start = loop.time()
    try:
        while not stop.is_set():
            timeout = args.interval
            if args.duration is not None:
                timeout = min(timeout, max(0.0, start + args.duration - loop.time()))
            stopper = asyncio.ensure_future(stop.wait())
            done, _ = await asyncio.wait([stopper, *waiters], timeout=timeout,
                                         return_when=asyncio.FIRST_COMPLETED)
            stopper.cancel()
            if any(w in done for w in waiters) or (
                args.duration is not None and loop.time() - start >= args.duration
            ):
                break
            if not stop.is_set():
                stats = rx.stats()
                notices.check(stats)
                view.update(stats)
    finally:
        for w in waiters:
            w.cancel()
        stats = rx.stats()
        await rx.close()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.remove_signal_handler(sig)
    view.final(stats)
    report_output("listen", view, what="stdout" if args.json else "stderr")
    return 0


def run(args: argparse.Namespace) -> int:
    from ._common import AddressError, parse_host_port
    from .contract import Failure, UsageError
    from .record import udp_sender_filter

    udp_sender_filter(args)  # --allow-from beside --tcp or --lsl is a usage error, before all
    if getattr(args, "lsl", None):  # an LSL stream instead of a receiver (docs/LSL.md)
        from .lsl import listen_lsl

        return listen_lsl(args)
    udp = tcp = None
    try:
        if args.tcp:
            tcp = parse_host_port(args.tcp, default_host="127.0.0.1", what="--tcp address")
            if tcp[1] == 0:
                raise UsageError(f"--tcp {args.tcp}: port 0 is not a destination",
                                 "give the server's port, e.g. 7012")
        else:
            udp = parse_host_port(args.udp or DEFAULT_UDP, what="--udp address")
    except AddressError as exc:
        raise UsageError(str(exc)) from None
    import socket

    from ..live import run as run_loop

    try:
        return run_loop(_main(args, udp, tcp))
    except socket.gaierror as exc:
        raise Failure(f"cannot resolve {(udp or tcp)[0]!r} ({exc.strerror or exc})",
                      "check the host name or use an IP address") from None

"""``mocapstream subscribe URL``: subscribe to a publisher and show per-avatar rate and loss.

The view is ``listen``'s (``mocapstream.live.view``): the subscription's counters are put in the
receiver's stats shape, and ZeroMQ's own losses (frames the publisher sent that never arrived)
are named in the title line, next to the frame-number gaps in the table.
"""

from __future__ import annotations

import argparse
import sys
import time

HELP = "Subscribe to a mocapstream ZeroMQ publisher and show rate, gaps and drops per avatar."

LIVE = True  # runs until stopped: Ctrl-C is a normal end


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from .contract import non_negative_int, positive_float, positive_int, zmq_url

    parser.add_argument(
        "url",
        nargs="?",
        type=zmq_url(bind=False),
        default="tcp://127.0.0.1:7020",
        help="publisher endpoint (default tcp://127.0.0.1:7020)",
    )
    parser.add_argument(
        "--avatar", type=non_negative_int, action="append", metavar="N",
        help="only this avatar (repeatable)"
    )
    parser.add_argument("--frames", type=positive_int, metavar="N", help="stop after N frames")
    parser.add_argument("--duration", type=positive_float, metavar="S",
                        help="stop after S seconds")
    parser.add_argument("--json", action="store_true", help="one JSON stats line a second")
    parser.add_argument(
        "--hwm", type=positive_int, default=256, metavar="N",
        help="receive high-water mark in messages (default 256; with --max-message-bytes it "
        "bounds what libzmq queues: 256 x 2 MiB = 512 MiB)",
    )
    parser.add_argument(
        "--max-message-bytes", type=positive_int, default=2 << 20, metavar="B",
        help="largest message part libzmq reads (default 2 MiB); a larger one costs the "
        "connection, which is made again and counted as a reconnect",
    )
    from ._common import add_curve_client_arguments

    add_curve_client_arguments(parser)


def as_receiver_stats(stats: dict, rates: dict[str, float]) -> dict:
    """A subscription's ``stats()`` in the shape ``Receiver.stats()`` has (for the live view)."""
    streams = {}
    for a, s in stats.get("avatars", {}).items():
        streams[a] = {
            "avatar": int(a),
            "name": s.get("name", ""),
            "frames": s["received"],
            "rate_hz": round(rates.get(a, 0.0), 1),
            "gaps": s["gaps"],
            "dropped": s["dropped"],
            "duplicates": s["duplicates"],
            "reordered": s["reordered"],
            "restarts": s["restarts"],
            "last_frame": s["last_frame"],
        }
    return {
        "receiver": {
            "format": f"zmq {stats.get('url', '')}",
            "uptime_s": stats.get("elapsed_s", 0.0),
            "frames": stats.get("received", 0),
            "malformed": stats.get("malformed_by_kind", {}),
            "malformed_total": stats.get("malformed", 0),
            "dropped": stats.get("dropped", 0),
            "refused_by_publisher": stats.get("refused", 0),
        },
        "streams": streams,
    }


async def _main(args: argparse.Namespace) -> int:
    import asyncio

    from mocapstream.zmq import EnvelopeVersionError, subscribe

    from ._common import curve_client_kwargs, live_view, report_output
    from .record import install_stop_signals

    curve = curve_client_kwargs(args)

    stop = asyncio.Event()
    install_stop_signals(stop)
    started = time.monotonic()
    deadline = None if args.duration is None else started + args.duration
    loop = asyncio.get_running_loop()
    # written off the loop (a slow reader drops view lines, never frames); its reader gone: stop
    view = live_view(sys.stdout if args.json else sys.stderr, json_lines=args.json,
                     command="subscribe",
                     on_broken=lambda: loop.call_soon_threadsafe(stop.set))
    from .notices import Notices

    notices = Notices("subscribe", args.url)
    total = 0
    last: dict[str, int] = {}
    last_t = started
    next_report = started + 1.0

    def snapshot() -> dict:
        nonlocal last, last_t
        stats = sub.stats()
        now = time.monotonic()
        dt = max(now - last_t, 1e-9)
        avatars = stats.get("avatars", {})
        rates = {a: (s["received"] - last.get(a, 0)) / dt for a, s in avatars.items()}
        last = {a: s["received"] for a, s in avatars.items()}
        last_t = now
        notices.check({"received": stats.get("received", 0)})
        view.title = f"subscribe: zeromq dropped {stats.get('dropped', 0)}" + (
            f", reconnects {stats['reconnects']}" if stats.get("reconnects") else ""
        ) + (f", refused by the publisher {stats['refused']}" if stats.get("refused") else "")
        return as_receiver_stats(stats, rates)

    try:
        sub = subscribe(
            args.url,
            avatars=args.avatar,
            hwm=args.hwm,
            max_message_bytes=args.max_message_bytes,
            **curve,
        )
    except ValueError as exc:  # --hwm / --max-message-bytes out of range
        from mocapstream.errors import MocapstreamError

        from .contract import UsageError, cli_words

        if isinstance(exc, MocapstreamError):  # a key file that will not do: a failure
            raise

        raise UsageError(cli_words(str(exc), ["hwm", "max_message_bytes"])) from None
    async with sub:
        try:
            while not stop.is_set():
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    break
                if args.frames is not None and total >= args.frames:
                    break
                if now >= next_report:
                    view.update(snapshot())
                    next_report = now + 1.0
                try:
                    b = await sub.read(4096, timeout=min(0.25, max(next_report - now, 0.01)))
                except TimeoutError:
                    continue
                total += len(b)
        except EnvelopeVersionError as exc:  # a publisher of another mocapstream version
            from .contract import Failure

            raise Failure(str(exc), "run the same mocapstream version on both ends") from None
        last_stats = snapshot()
    view.final(last_stats)
    report_output("subscribe", view, what="stdout" if args.json else "stderr")
    return 0


def run(args: argparse.Namespace) -> int:
    from mocapstream.live import run as run_loop

    return run_loop(_main(args))


__all__ = ["as_receiver_stats"]

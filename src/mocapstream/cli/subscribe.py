"""``mocapstream subscribe URL``: subscribe to a publisher and show per-avatar rate and loss."""

from __future__ import annotations

import argparse
import json
import sys
import time

HELP = "Subscribe to a mocapstream ZeroMQ publisher and print rate, gaps and drops per avatar."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("url", nargs="?", default="tcp://127.0.0.1:7020", help="publisher endpoint")
    parser.add_argument(
        "--avatar", type=int, action="append", metavar="N", help="only this avatar (repeatable)"
    )
    parser.add_argument("--frames", type=int, metavar="N", help="stop after N frames")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    parser.add_argument("--json", action="store_true", help="one JSON stats line a second")


def view(stats: dict, rates: dict[str, float]) -> str:
    """One line: received, rate, gaps, ZeroMQ drops per avatar, malformed."""
    parts = []
    for a, s in stats.get("avatars", {}).items():
        name = f" {s['name']!r}" if s.get("name") else ""
        parts.append(
            f"avatar {a}{name}: {s['received']} frames {rates.get(a, 0.0):.0f}/s "
            f"gaps {s['gaps']} dropped {s['dropped']}"
            + (f" restarts {s['restarts']}" if s["restarts"] else "")
        )
    if not parts:
        parts.append(f"waiting for frames from {stats.get('url')}")
    if stats.get("malformed"):
        parts.append(f"malformed {stats['malformed']}")
    return "  |  ".join(parts)


async def _main(args: argparse.Namespace) -> int:
    import asyncio

    from mocapstream.zmq import EnvelopeVersionError, subscribe

    from .record import install_stop_signals

    stop = asyncio.Event()
    install_stop_signals(stop)
    started = time.monotonic()
    deadline = None if args.duration is None else started + args.duration
    tty = sys.stderr.isatty() and not args.json
    total = 0
    last: dict[str, int] = {}
    last_t = started
    next_report = started + 1.0

    def report(final: bool = False) -> None:
        nonlocal last, last_t
        stats = sub.stats()
        now = time.monotonic()
        dt = max(now - last_t, 1e-9)
        rates = {
            a: (s["received"] - last.get(a, 0)) / dt for a, s in stats.get("avatars", {}).items()
        }
        last = {a: s["received"] for a, s in stats.get("avatars", {}).items()}
        last_t = now
        if args.json:
            print(json.dumps({**stats, "rates_hz": rates}), flush=True)
        elif tty and not final:
            print("\r\x1b[K" + view(stats, rates), end="", file=sys.stderr, flush=True)
        else:
            print(view(stats, rates), file=sys.stderr, flush=True)

    async with subscribe(args.url, avatars=args.avatar) as sub:
        try:
            while not stop.is_set():
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    break
                if args.frames is not None and total >= args.frames:
                    break
                if now >= next_report:
                    report()
                    next_report = now + 1.0
                try:
                    b = await sub.read(4096, timeout=min(0.25, max(next_report - now, 0.01)))
                except TimeoutError:
                    continue
                total += len(b)
        except EnvelopeVersionError as exc:
            print(f"\nmocapstream subscribe: {exc}", file=sys.stderr)
            return 3
        if tty:
            print(file=sys.stderr)
        report(final=True)
    return 0


def run(args: argparse.Namespace) -> int:
    from mocapstream.live import run as run_loop

    return run_loop(_main(args))

"""``mocapstream demo``: the main job on its bundled default, no suit needed.

A replay server streams the bundled capture over loopback as Axis Studio broadcasts it, a
receiver decodes it live (the same view as ``mocapstream listen``), and a summary compares what
was sent with what arrived. Exit status 0 only when every frame sent arrived, with no gaps.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

HELP = "Replay the bundled capture to a receiver on loopback and show it live, then a summary."

DEFAULT_FIXTURE = "walk-60hz.csv.gz"

LIVE = True  # Ctrl-C ends the stream early; the summary still counts what was sent


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..codecs import FORMATS
    from .contract import positive_float

    parser.add_argument("--seconds", type=positive_float, default=5.0, metavar="S",
                        help="how long to stream (default 5; Ctrl-C stops earlier)")
    parser.add_argument("--format", default="calc", choices=list(FORMATS),
                        help=f"wire format: {', '.join(FORMATS)} (default calc)")
    parser.add_argument("--capture", default=None, metavar="PATH",
                        help=f"stream this capture instead of the bundled {DEFAULT_FIXTURE}")
    parser.add_argument("--interval", type=positive_float, default=1.0, metavar="S",
                        help="live view refresh (default 1 s)")
    parser.add_argument("--json", action="store_true",
                        help="no live view; print the summary as one JSON object")


def summarize(replay: dict, stats: dict, skeleton_names: tuple[str, ...]) -> dict:
    """Sent vs received, gaps and Lost rates: what the demo's exit status is decided on."""
    streams = stats.get("streams", {})
    received = sum(s["frames"] for s in streams.values())
    gaps = sum(s["gaps"] for s in streams.values())
    duplicates = sum(s["duplicates"] for s in streams.values())
    malformed = stats.get("receiver", {}).get("malformed_total", 0)
    lost_pct = None
    worst: list[tuple[str, float]] = []
    for s in streams.values():
        if s.get("lost_pct") is not None:
            lost_pct = s["lost_pct"]
        rates = s.get("lost_rate") or []
        pairs = [(skeleton_names[i], 100.0 * r) for i, r in enumerate(rates)
                 if r is not None and r > 0]
        worst = sorted(pairs, key=lambda p: -p[1])[:5]
    sent = replay["frames_sent"]
    ok = sent > 0 and received == sent and gaps == 0 and malformed == 0
    return {
        "ok": ok,
        "frames_sent": sent,
        "frames_received": received,
        "gaps": gaps,
        "duplicates": duplicates,
        "malformed": malformed,
        "lost_pct": lost_pct,
        "lost_pct_by_segment": {name: round(p, 3) for name, p in worst},
        "format": replay["format"],
        "rate_hz": replay["rate_hz"],
        "send_jitter_us": {k: replay["jitter"][k] for k in ("p50_us", "p99_us", "max_us")},
        "latency_us": next(iter(streams.values()), {}).get("latency") if streams else None,
    }


def format_result(r: dict, *, where: str, capture: str) -> str:
    j = r["send_jitter_us"]
    lines = [
        f"replayed {capture} as {r['format']} at {r['rate_hz']:g} Hz to {where}",
        f"frames sent {r['frames_sent']}, received {r['frames_received']}, gaps {r['gaps']}, "
        f"duplicates {r['duplicates']}, malformed {r['malformed']}",
    ]
    if r["lost_pct"] is None:
        lines.append(f"Lost: not carried by {r['format']}")
    else:
        most = ", ".join(f"{n} {p:.1f} %" for n, p in r["lost_pct_by_segment"].items())
        lines.append(f"Lost: {r['lost_pct']:.2f} % of segment-frames"
                     + (f"; most: {most}" if most else ""))
    if j["p50_us"] is not None:
        lines.append(f"send jitter p50 {j['p50_us']:g} us, p99 {j['p99_us']:g} us")
    lat = r.get("latency_us") or {}
    if lat.get("p50_us") is not None:
        lines.append(f"receive-to-delivery latency p50 {lat['p50_us']:g} us, "
                     f"p99 {lat['p99_us']:g} us")
    lines.append("OK: every frame sent was received, no gaps" if r["ok"] else
                 "FAILED: frames sent and received differ, or gaps / malformed packets")
    return "\n".join(lines)


async def _main(args: argparse.Namespace) -> int:
    import asyncio
    import contextlib
    import signal

    from ..errors import MocapstreamError
    from ..fixtures import path as fixture_path
    from ..live import Receiver
    from ..live.line_writer import write_bounded
    from ..live.view import LiveView
    from ..replay import ReplayServer
    from ..skeleton import AXIS_STUDIO

    capture: Any = args.capture or fixture_path(DEFAULT_FIXTURE)
    label = args.capture or DEFAULT_FIXTURE
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    view = None if args.json else LiveView(sys.stderr, title="mocapstream demo", background=True)
    from .contract import Failure

    # the receiver reads the skeleton the capture's records go out with (its own, where it says)
    rx = Receiver(udp=("127.0.0.1", 0), format=args.format, capacity=8192,
                  skeleton=_own_skeleton(capture))
    try:
        await rx.start()
    except OSError as exc:
        await rx.close()
        raise Failure(f"cannot listen on UDP 127.0.0.1: {exc.strerror or exc}") from None
    rx.on_frame(lambda frames: None)  # delivery latency is measured at the callback
    try:
        server = ReplayServer(capture, udp=rx.bound_address, format=args.format, loop=True,
                              duration=args.seconds)
        async with server:
            for note in server.notes:
                print(f"mocapstream demo: {note}", file=sys.stderr)
            done = asyncio.ensure_future(server.wait_done())
            while not done.done() and not stop.is_set():
                stopper = asyncio.ensure_future(stop.wait())
                await asyncio.wait({done, stopper}, timeout=args.interval,
                                   return_when=asyncio.FIRST_COMPLETED)
                stopper.cancel()
                if view is not None and not done.done() and not stop.is_set():
                    view.update(rx.stats())
            if not done.done():
                done.cancel()
            elif done.exception() is not None:
                raise done.exception()
        replay = server.summary()
        # everything sent is on loopback already: wait (bounded) until it has been read
        with contextlib.suppress(TimeoutError):
            await rx.wait_for_frames(replay["frames_sent"], timeout=2.0)
        stats = rx.stats()
    except ValueError as exc:  # the capture cannot go out in --format (a CaptureError is one)
        if isinstance(exc, MocapstreamError):
            raise
        raise Failure(str(exc)) from None
    finally:
        host, port = rx.bound_address or ("127.0.0.1", 0)
        await rx.close()
    result = summarize(replay, stats, AXIS_STUDIO.names)
    if args.json:
        from .report import json_line, live_stats

        shared = live_stats(stats)
        body = {**{k: shared[k] for k in ("frames", "gaps", "duplicates", "reordered", "restarts",
                                          "malformed", "malformed_total", "per_avatar")},
                **{k: v for k, v in result.items() if k not in ("malformed", "latency_us")},
                "latency_ms": next((p["latency_ms"] for p in shared["per_avatar"].values()), None),
                "duration_s": replay.get("duration_s"), "replay": replay, "receiver": stats}
        write_bounded(sys.stdout, json_line("demo", "summary", body))
    else:
        from ._common import report_output

        assert view is not None
        view.final(stats, then=format_result(result, where=f"UDP {host}:{port} (loopback)",
                                             capture=label) + "\n")
        report_output("demo", view, what="stderr")
    return 0 if result["ok"] else 1


def run(args: argparse.Namespace) -> int:
    import asyncio

    return asyncio.run(_main(args))


def _own_skeleton(capture: Any) -> str | None:
    """The skeleton a capture says its records follow (a CSV's header, an MCAP's session); None
    where it does not say, or cannot be read (the replay then reports what is wrong)."""
    from ..capture.open import open_capture

    try:
        with open_capture(capture) as cap:
            return cap.metadata.get("skeleton")
    except Exception:
        return None

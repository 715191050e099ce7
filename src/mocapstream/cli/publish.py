"""``mocapstream publish``: receive a stream and publish every frame on a ZeroMQ socket."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from .record import (
    add_source_arguments,
    install_stop_signals,
    receiver_kwargs,
    resolve_skeleton,
    source_label,
)

HELP = "Receive a stream (UDP or TCP) and publish every frame over ZeroMQ (msgpack envelopes)."

LIVE = True  # runs until stopped: Ctrl-C is a normal end


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from .contract import positive_float, positive_int, zmq_url

    add_source_arguments(parser, zmq=False)
    parser.add_argument(
        "--bind",
        default="tcp://127.0.0.1:7020",
        type=zmq_url(bind=True),
        metavar="URL",
        help="ZeroMQ endpoint to bind (default tcp://127.0.0.1:7020)",
    )
    parser.add_argument(
        "--bind-any",
        action="store_true",
        help="allow binding a non-loopback address without CURVE (no authentication: trusted "
        "networks only); not needed with --curve-secret",
    )
    parser.add_argument(
        "--curve-secret", metavar="FILE",
        help="this publisher's secret key file (NAME.key_secret from 'mocapstream keys "
        "generate', mode 0600): CURVE encryption and authentication; with --curve-allow. Any "
        "address may then be bound without --bind-any",
    )
    parser.add_argument(
        "--curve-allow", metavar="DIR",
        help="directory of the public key files (*.key) of the subscribers let in; reread when "
        "it changes (no restart); the others are refused, counted and logged once per key",
    )
    parser.add_argument(
        "--allow", metavar="HOST[,HOST...]", action="append",
        help="accept connections only from these IP addresses (ZAP; repeatable), with or "
        "without CURVE; others are refused and counted. Alone it still needs --bind-any",
    )
    parser.add_argument(
        "--hwm",
        type=positive_int,
        default=None,
        metavar="N",
        help="send high-water mark in messages per subscriber (default 20000)",
    )
    parser.add_argument("--frames", type=positive_int, metavar="N", help="stop after N frames")
    parser.add_argument("--duration", type=positive_float, metavar="S",
                        help="stop after S seconds")
    parser.add_argument(
        "--json", action="store_true", help="one JSON stats line a second (and a final one)"
    )
    parser.add_argument("--quiet", action="store_true", help="no periodic stats")


async def _main(args: argparse.Namespace) -> int:
    import asyncio

    from mocapstream import Receiver
    from mocapstream.capture.recorder import source_names
    from mocapstream.live.line_writer import write_bounded
    from mocapstream.zmq import DEFAULT_HWM, Publisher
    from mocapstream.zmq.publisher import _is_loopback_url

    from ._common import live_view, report_output
    from .contract import Failure, UsageError
    from .record import udp_sender_filter

    udp_sender_filter(args)  # a bad --allow-from is a usage error before anything binds
    if (args.curve_secret is None) != (args.curve_allow is None):
        raise UsageError("--curve-secret and --curve-allow go together",
                         "give the publisher's secret key file and the directory of the "
                         "subscribers' public keys")
    allow = None
    if args.allow:
        from mocapstream.zmq.security import parse_addresses

        try:
            allow = parse_addresses(",".join(args.allow).split(","))
        except ValueError as exc:
            raise UsageError(f"--{exc}") from None
    if not args.bind_any and args.curve_secret is None and not _is_loopback_url(args.bind):
        raise UsageError(
            f"--bind {args.bind} is not a loopback address",
            "secure it with --curve-secret and --curve-allow, or add --bind-any to publish to "
            "other machines without authentication (trusted networks only)",
        )
    try:
        pub = Publisher(
            args.bind,
            hwm=args.hwm or DEFAULT_HWM,
            allow_remote=args.bind_any,
            curve_secret=args.curve_secret,
            curve_allow=args.curve_allow,
            allow=allow,
        )
    except OSError as exc:  # the address is in use, not this machine's, ...
        from .contract import describe

        raise Failure(describe(exc)[1]) from None
    from mocapstream.capture.pose_records import FrameRecords

    resolve_skeleton(args)
    records = FrameRecords(None, skeleton=args.skeleton, rotation_order=args.rotation_order)
    stop = asyncio.Event()
    install_stop_signals(stop)
    started = time.monotonic()
    deadline = None if args.duration is None else started + args.duration
    names: dict[int, str] = {}
    errors: list[BaseException] = []
    view = None
    try:
        try:
            rx = Receiver(**receiver_kwargs(args))
        except ValueError as exc:  # an option the receiver refuses
            raise UsageError(str(exc)) from None
        done = asyncio.Event()

        def on_frames(frames: Any) -> None:
            """Runs in the receiver, once per receive batch: every frame, no queue between
            (a subscription adds wake-ups and a copy per frame; the publisher copies anyway)."""
            if done.is_set():
                return
            if args.frames is not None:
                frames = frames[: args.frames - pub.frames_sent]
                if pub.frames_sent + len(frames) >= args.frames:
                    done.set()
            frames = records.convert(frames)  # BVH poses -> records
            if len(frames) and int(frames["avatar"][0]) not in names:  # one avatar per call
                avatar = int(frames["avatar"][0])
                names[avatar] = getattr(rx.stream(avatar), "name", "") or ""
            try:
                pub.publish(frames, name=names)
            except Exception as exc:  # a callback error must reach the user, not vanish
                errors.append(exc)
                done.set()
                raise

        # registered before the socket opens: the first frame is published too
        remove = rx.on_frame(on_frames)
        try:
            await rx.start()
        except OSError as exc:  # the --udp port is busy, the --tcp host unknown, ...
            await rx.close()
            from .contract import describe

            raise Failure(f"cannot receive from {source_label(args)}: {describe(exc)[1]}") from None
        async with rx:
            view = (
                None
                if args.quiet
                else live_view(sys.stdout if args.json else sys.stderr, json_lines=args.json,
                               command="publish")
            )
            guard = ""
            if pub.security is not None:
                s = pub.security.stats()
                guard = (f", CURVE: {s['allowed_keys']} keys allowed" if pub.security.curve
                         else "") + (f", addresses {','.join(allow)}" if allow else "")
            print(
                f"mocapstream publish: {source_label(args)} -> {pub.endpoint} (SNDHWM "
                f"{pub.hwm}{guard})",
                file=sys.stderr,
                flush=True,
            )
            from .notices import Notices

            notices = Notices("publish", source_label(args), wire_format=args.format)
            last_sent = 0
            while not stop.is_set() and not done.is_set():
                now = time.monotonic()
                wait = 1.0 if deadline is None else min(1.0, deadline - now)
                if wait <= 0:
                    break
                stop_task = asyncio.ensure_future(stop.wait())
                done_task = asyncio.ensure_future(done.wait())
                await asyncio.wait({stop_task, done_task}, timeout=wait)
                stop_task.cancel()
                done_task.cancel()
                stats = rx.stats()
                notices.check(stats)
                names.update(source_names(stats))
                if view is not None:
                    sent = pub.frames_sent - last_sent
                    published = pub.stats()
                    view.title = f"publish -> {pub.endpoint} {pub.frames_sent} sent ({sent}/s)" + (
                        f", refused attempts {published['refused']}"
                        if published.get("refused") else "")
                    view.update({**stats, "published": published})
                last_sent = pub.frames_sent
            remove()
            dropped = {"output_lines_dropped": view.dropped} if view is not None else {}
            final = {"published": pub.stats(), **rx.stats(), **dropped}
    finally:
        pub.close()
    # the stats go out through the view's thread; the final line waits, at most FINAL_TIMEOUT_S
    from .report import json_line, live_stats

    text = json_line("publish", "summary", live_stats(final)) if args.json and not errors else ""
    if view is not None:
        view.close(text)
        report_output("publish", view, what="stdout" if args.json else "stderr")
    elif text:
        write_bounded(sys.stdout, text)
    if errors:
        raise Failure(f"publishing failed: {errors[0]}")
    return 0


def run(args: argparse.Namespace) -> int:
    from mocapstream.live import run as run_loop

    return run_loop(_main(args))

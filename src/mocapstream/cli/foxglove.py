"""``mocapstream foxglove``: receive a live stream and serve it to Foxglove / Lichtblick.

The wiring, receiver -> subscription -> ``SceneEncoder`` -> ``LiveServer`` (docs/FOXGLOVE.md,
"Live"). The receiver never waits for the viewers: frames are read from a ``ring`` subscription
(a reader that falls a full ring behind skips to the oldest frame held, and the frames it missed
are counted as subscriber drops); each batch read is encoded and logged by one worker thread
while the loop goes on receiving (frames arriving meanwhile wait in the ring, and the next read
takes them all). The SDK queues each client's messages and drops a slow client's oldest
(``--backlog``). Frames of an avatar nobody subscribes to are not encoded (counted unviewed).
"""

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

HELP = (
    "Receive a stream (UDP, TCP or ZeroMQ) and serve it live to Foxglove / Lichtblick over "
    "WebSocket (ws://localhost:8765): per avatar /avatar/<i>/tf and /avatar/<i>/skeleton."
)

LIVE = True  # runs until stopped: Ctrl-C is a normal end

FEATURE = "mocapstream foxglove"
#: Frames one read takes from the subscription (what waited while the worker was busy).
READ_BATCH = 4096


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from .contract import non_negative_int, positive_float, positive_int

    add_source_arguments(parser, zmq=True)
    parser.add_argument("--host", default="127.0.0.1", metavar="HOST",
                        help="WebSocket address to bind (default 127.0.0.1: this machine only)")
    parser.add_argument("--port", type=non_negative_int, default=8765, metavar="PORT",
                        help="WebSocket port (default 8765; 0: a free port, printed)")
    parser.add_argument(
        "--bind-any", action="store_true",
        help="allow a non-loopback --host (no authentication: trusted networks only)",
    )
    parser.add_argument(
        "--avatars", type=non_negative_int, default=0, metavar="N",
        help="advertise the channels of avatars 0..N-1 at start (default: each when its first "
        "frame arrives)",
    )
    parser.add_argument(
        "--backlog", type=positive_int, default=None, metavar="N",
        help="messages queued per viewer before its oldest are dropped (default 1024, two a "
        "frame)",
    )
    parser.add_argument("--frames", type=positive_int, metavar="N",
                        help="stop after N frames received")
    parser.add_argument("--duration", type=positive_float, metavar="S",
                        help="stop after S seconds")
    parser.add_argument("--json", action="store_true",
                        help="one JSON stats line a second and a final summary, on stdout")
    parser.add_argument("--quiet", action="store_true", help="no periodic stats")


class ScenePump:
    """Encodes batches of frames (or BVH poses) and logs them on the server; runs in the worker
    thread, one batch at a time."""

    def __init__(self, server: Any, skeleton: Any) -> None:
        from mocapstream.codecs.pose import POSE_DTYPE
        from mocapstream.scene.foxglove import SceneEncoder

        self.server = server
        self.encoder = SceneEncoder(skeleton=skeleton)
        self._pose_dtype = POSE_DTYPE
        self.unviewed = 0  # frames of avatars nobody subscribed to: not encoded
        self.cpu_ns = 0  # this thread's time encoding and logging

    def publish(self, frames: Any) -> None:
        import numpy as np

        t0 = time.thread_time_ns()
        server = self.server
        avatars = np.unique(frames["avatar"]).tolist()
        for avatar in avatars:
            if avatar not in server:
                server.add_avatar(avatar)
        viewed = [a for a in avatars if server.viewed(a)]
        if len(viewed) < len(avatars):
            keep = np.isin(frames["avatar"], viewed)
            self.unviewed += len(frames) - int(keep.sum())
            frames = frames[keep]
        if len(frames):
            # the receive time, the moment the frame arrived (a ZeroMQ publisher's receiver's)
            times = frames["recv_wall_ns"].astype(np.int64)
            if not times.all():
                times = np.where(times == 0, time.time_ns(), times)
            if frames.dtype == self._pose_dtype:
                msgs = self.encoder.encode_poses(frames, times)
            else:
                msgs = self.encoder.encode_frames(frames, times)
            server.log(msgs)
        self.cpu_ns += time.thread_time_ns() - t0


async def _main(args: argparse.Namespace) -> int:
    import asyncio
    import concurrent.futures

    from mocapstream.codecs.registry import skeleton_for
    from mocapstream.errors import require_extra
    from mocapstream.live.line_writer import LineWriter, write_bounded
    from mocapstream.scene.live_server import DEFAULT_BACKLOG, LiveServer, is_loopback

    from ._common import live_view, report_output
    from .contract import Failure, UsageError

    if args.port > 65535:
        raise UsageError(f"--port {args.port}: a port is 0-65535")
    if not args.bind_any and not is_loopback(args.host):
        raise UsageError(
            f"--host {args.host} is not a loopback address",
            "add --bind-any to serve other machines (no authentication: trusted networks only)",
        )
    require_extra("foxglove", "foxglove", FEATURE)  # before anything opens: a one-line hint
    resolve_skeleton(args)
    skeleton = skeleton_for(args.format, args.skeleton)
    label = source_label(args)
    notes = LineWriter(sys.stderr, max_pending=256)  # never blocks the loop or the SDK
    say = lambda text: notes.write(f"mocapstream foxglove: {text}\n")  # noqa: E731
    try:
        server = LiveServer(host=args.host, port=args.port, backlog=args.backlog or DEFAULT_BACKLOG,
                            on_event=say, feature=FEATURE)
    except RuntimeError as exc:  # the SDK's bind error (port in use, address not here)
        notes.close(timeout=2.0)
        why = str(exc).removeprefix("FoxgloveError: ")
        raise Failure(f"cannot serve on {args.host}:{args.port}: {why}") from None
    stop = asyncio.Event()
    install_stop_signals(stop)
    worker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="mocapstream-foxglove")
    pump = ScenePump(server, skeleton)
    zmq = getattr(args, "zmq", None)
    errors: list[BaseException] = []
    view = None
    received = 0
    rx: Any = None
    sub: Any = None
    try:
        for avatar in range(args.avatars):
            server.add_avatar(avatar)
        if zmq:
            from mocapstream.zmq import subscribe

            sub = subscribe(zmq)
        else:
            from mocapstream import Receiver

            try:
                rx = Receiver(**receiver_kwargs(args))
            except ValueError as exc:  # an option the receiver refuses
                raise UsageError(str(exc)) from None
            # subscribed before the socket opens: the first frame is served too
            sub = rx.subscribe(policy="ring")
            try:
                await rx.start()
            except OSError as exc:  # the --udp port is busy, the --tcp host unknown, ...
                await rx.close()
                from .contract import describe

                raise Failure(f"cannot receive from {label}: {describe(exc)[1]}") from None
        say(f"{label} -> {server.url} (open it in Foxglove or Lichtblick: "
            f"Open connection, Foxglove WebSocket)")
        if args.port == 0:
            say(f"port {server.port}")
        loop = asyncio.get_running_loop()
        done = asyncio.Event()

        async def pump_frames() -> None:
            nonlocal received
            while not done.is_set():
                frames = await sub.read(READ_BATCH)
                if not len(frames):
                    break  # the source closed
                if args.frames is not None:
                    frames = frames[: args.frames - received]
                received += len(frames)
                try:
                    await loop.run_in_executor(worker, pump.publish, frames)
                except Exception as exc:  # an encoding bug must reach the user, not vanish
                    errors.append(exc)
                    done.set()
                    raise
                if args.frames is not None and received >= args.frames:
                    done.set()

        task = asyncio.ensure_future(pump_frames())
        view = None if args.quiet else live_view(sys.stdout if args.json else sys.stderr,
                                                 json_lines=args.json, command="foxglove")
        from .notices import Notices

        notices = Notices("foxglove", label, wire_format=args.format)
        started = time.monotonic()
        deadline = None if args.duration is None else started + args.duration
        last = 0
        while not stop.is_set() and not done.is_set() and not task.done():
            wait = 1.0 if deadline is None else min(1.0, deadline - time.monotonic())
            if wait <= 0:
                break
            waiters = {asyncio.ensure_future(stop.wait()), asyncio.ensure_future(done.wait())}
            await asyncio.wait({*waiters, task}, timeout=wait,
                               return_when=asyncio.FIRST_COMPLETED)
            for w in waiters:
                w.cancel()
            stats = _source_stats(rx, sub)
            notices.check(stats)
            if view is not None:
                published = server.frames_published
                fx = server.stats()
                view.title = (f"foxglove -> {server.url} {published} frames published "
                              f"({published - last}/s), {fx['viewers']} viewer(s)")
                view.update({**stats, "foxglove": fx})
                last = published
        done.set()
        task.cancel()
        try:
            await task
        except (asyncio.CancelledError, Exception):
            pass
        final = _summary(rx, sub, server, pump, received)
    finally:
        worker.shutdown(wait=True)  # the batch being logged goes out first
        if rx is not None:
            await rx.close()
        elif sub is not None:
            sub.close()
        server.close()
        notes.close(timeout=2.0)
    from .report import json_line, live_stats

    if args.json and not errors:
        text = json_line("foxglove", "summary", live_stats(final))
    elif not args.json:
        text = _human(final)
    else:
        text = ""
    if view is not None:
        view.close(text)
        report_output("foxglove", view, what="stdout" if args.json else "stderr")
    elif text:
        write_bounded(sys.stdout if args.json else sys.stderr, text)
    if errors:
        raise Failure(f"serving failed: {errors[0]!r}")
    return 0


def _source_stats(rx: Any, sub: Any) -> dict:
    """``Receiver.stats()``-shaped stats of the source (a ZeroMQ subscription's converted)."""
    if rx is not None:
        return rx.stats()
    from .subscribe import as_receiver_stats

    return as_receiver_stats(sub.stats(), {})


def _summary(rx: Any, sub: Any, server: Any, pump: ScenePump, received: int) -> dict:
    """The final figures: the source's, what the subscription dropped, what was served."""
    stats = _source_stats(rx, sub)
    s = sub.stats()
    if rx is not None:  # a ring subscription: frames it skipped falling a full ring behind
        dropped = int(s.get("overrun_frames", 0)) + int(s.get("lost", 0))
    else:  # ZeroMQ: frames the publisher dropped for this subscriber
        dropped = int(s.get("dropped", 0))
    fx = server.stats()
    return {
        **stats,
        "frames_read": received,
        "frames_published": fx["frames_published"],
        "messages_published": fx["messages_published"],
        "frames_unviewed": pump.unviewed,
        "subscriber_dropped": dropped,
        "encode_cpu_s": round(pump.cpu_ns / 1e9, 3),
        "foxglove": fx,
    }


def _human(s: dict) -> str:
    from .report import live_stats

    shared = live_stats(s)
    malformed = shared["malformed_total"]
    kinds = ", ".join(f"{k} {v}" for k, v in sorted(shared["malformed"].items()))
    fx = s["foxglove"]
    return (
        f"mocapstream foxglove: {shared['frames']} frames received, {shared['gaps']} gaps, "
        f"{malformed} malformed{f' ({kinds})' if kinds else ''}; "
        f"{s['frames_published']} frames published to {fx['url']} "
        f"({s['messages_published']} messages, {fx['avatars']} avatar(s)), "
        f"{s['frames_unviewed']} not viewed, {s['subscriber_dropped']} subscriber drops\n"
    )


def run(args: argparse.Namespace) -> int:
    from mocapstream.live import run as run_loop

    return run_loop(_main(args))

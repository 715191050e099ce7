"""``mocapstream foxglove``: receive a live stream and serve it to Foxglove / Lichtblick.

The wiring, receiver -> subscription -> ``SceneEncoder`` -> ``LiveServer`` (docs/FOXGLOVE.md,
"Live"), in two processes so that encoding never takes the receiver's interpreter (its GIL):

- this process receives and reads a ``ring`` subscription (a reader a full ring behind skips to
  the oldest frame held; the frames it missed are counted as subscriber drops) and hands each
  batch read, as raw records, to the server process over a local SOCK_SEQPACKET socket, awaiting
  the socket without blocking the loop (while the server process is busy, frames wait in the
  ring and the next read takes them all);
- the server process (``python -m mocapstream.cli.foxglove --serve FD ...``, started first: a
  busy port fails before the receiver opens) runs the SDK's WebSocket server, encodes what
  arrives and logs it; it reports its port, its counters (a JSON line a second on its stdout) and
  what it serves (on the shared stderr). The SDK queues each client's messages and drops a slow
  client's oldest (``--backlog``). Frames of an avatar nobody subscribes to are not encoded
  (counted unviewed).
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
#: Frames one read takes from the subscription (what waited while the server was busy).
READ_BATCH = 4096
#: Bytes of records per message to the server process (SOCK_SEQPACKET keeps each whole).
CHUNK_BYTES = 256 * 1024
#: Socket buffer asked for on each side of the hand-over socket.
SOCKET_BUFFER = 4 << 20
#: Seconds the server process gives the SDK's server to stop at the end.
STOP_S = 2.0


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
    """Encodes batches of frames (or BVH poses) and logs them on the server; runs in the server
    process, one batch at a time."""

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


def serve(argv: list[str]) -> int:
    """The server process: ``--serve FD HOST PORT BACKLOG AVATARS SKELETON KIND``. Reads record
    batches from the socket FD, encodes and logs them; JSON lines on stdout for the parent."""
    import json
    import os
    import select
    import signal
    import socket
    import threading

    import numpy as np

    from mocapstream.codecs.pose import POSE_DTYPE
    from mocapstream.live.line_writer import LineWriter
    from mocapstream.record import FRAME_DTYPE
    from mocapstream.scene.live_server import LiveServer

    # Ctrl-C reaches the whole process group: this process ends when the receiver closes the
    # socket, after logging what it was handed, not halfway through a batch
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    fd, host, port, backlog, avatars, skeleton, kind = argv
    dtype = POSE_DTYPE if kind == "pose" else FRAME_DTYPE
    sock = socket.socket(fileno=int(fd))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER)
    notes = LineWriter(sys.stderr, max_pending=256)  # never blocks this loop or the SDK

    def say(text: str) -> None:
        notes.write(f"mocapstream foxglove: {text}\n")

    def tell(**what: Any) -> None:  # the parent reads every line: a plain blocking write
        sys.stdout.write(json.dumps(what) + "\n")
        sys.stdout.flush()

    try:
        server = LiveServer(host=host, port=int(port), backlog=int(backlog), on_event=say,
                            feature=FEATURE)
    except RuntimeError as exc:  # the SDK's bind error (port in use, address not here)
        tell(error=str(exc).removeprefix("FoxgloveError: "))
        notes.close(timeout=2.0)
        return 1
    pump = ScenePump(server, skeleton)

    def counters(final: bool = False) -> None:
        tell(kind="final" if final else "stats", unviewed=pump.unviewed,
             encode_cpu_s=round(pump.cpu_ns / 1e9, 3), **server.stats())

    try:
        for avatar in range(int(avatars)):
            server.add_avatar(avatar)
        tell(port=server.port, url=server.url)
        buf = bytearray(CHUNK_BYTES + dtype.itemsize)
        view = memoryview(buf)
        sock.setblocking(False)
        last = time.monotonic()
        ended = False
        while not ended:
            readable, _, _ = select.select([sock], [], [], 1.0)
            parts = []
            while readable and sum(len(p) for p in parts) < READ_BATCH:  # what waits: a batch
                try:
                    n = sock.recv_into(buf)
                except BlockingIOError:
                    break
                if n == 0:
                    ended = True  # the receiver closed its end: everything sent has been read
                    break
                parts.append(np.frombuffer(view[:n], dtype=dtype).copy())
            if parts:
                pump.publish(parts[0] if len(parts) == 1 else np.concatenate(parts))
            now = time.monotonic()
            if now - last >= 1.0:
                counters()
                last = now
        counters(final=True)
    finally:
        # the SDK's stop waits for its clients' sockets, for tens of seconds when a viewer
        # stopped reading: give it STOP_S, then leave (the exit closes every socket)
        closer = threading.Thread(target=server.close, daemon=True)
        closer.start()
        closer.join(STOP_S)
        notes.close(timeout=2.0)
        if closer.is_alive():
            sys.stdout.flush()
            os._exit(0)
    return 0


async def _main(args: argparse.Namespace) -> int:
    import asyncio
    import json
    import socket

    import numpy as np

    from mocapstream.codecs.registry import skeleton_for
    from mocapstream.errors import require_extra
    from mocapstream.live.line_writer import LineWriter, write_bounded
    from mocapstream.scene.live_server import DEFAULT_BACKLOG, is_loopback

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
    skeleton = skeleton_for(args.format, args.skeleton).name
    label = source_label(args)
    zmq = getattr(args, "zmq", None)
    from ._common import curve_client_kwargs

    curve = curve_client_kwargs(args)  # a half-given pair is a usage error before anything
    from .record import udp_sender_filter

    udp_sender_filter(args)  # and so is --allow-from beside another source
    kind = "frame"
    if not zmq:
        from mocapstream.codecs import FORMATS
        from mocapstream.codecs.pose import POSE_DTYPE

        kind = "pose" if FORMATS[args.format].dtype == POSE_DTYPE else "frame"
    try:
        mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    except (AttributeError, OSError) as exc:  # Windows has none
        raise Failure(f"this system has no Unix SOCK_SEQPACKET sockets ({exc}): the foxglove "
                      "command hands frames to its server process over one (Linux)") from None
    mine.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
    mine.setblocking(False)
    child = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "mocapstream.cli.foxglove", "--serve", str(theirs.fileno()),
        args.host, str(args.port), str(args.backlog or DEFAULT_BACKLOG), str(args.avatars),
        skeleton, kind,
        pass_fds=(theirs.fileno(),), stdout=asyncio.subprocess.PIPE,
        stdin=asyncio.subprocess.DEVNULL,
    )
    theirs.close()
    latest: dict = {}
    reader: Any = None
    errors: list[BaseException] = []
    view = None
    received = 0
    rx: Any = None
    sub: Any = None
    stop = asyncio.Event()
    install_stop_signals(stop)
    loop = asyncio.get_running_loop()
    notes = LineWriter(sys.stderr, max_pending=16)

    def say(text: str) -> None:
        notes.write(f"mocapstream foxglove: {text}\n")

    try:
        first = json.loads((await child.stdout.readline()) or b'{"error": "it exited"}')
        if "error" in first:
            raise Failure(f"cannot serve on {args.host}:{args.port}: {first['error']}")

        async def read_counters() -> None:
            while True:
                line = await child.stdout.readline()
                if not line:
                    return
                latest.update(json.loads(line))

        reader = asyncio.ensure_future(read_counters())
        if zmq:
            from mocapstream.zmq import subscribe

            sub = subscribe(zmq, **curve)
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
                from .contract import describe

                raise Failure(f"cannot receive from {label}: {describe(exc)[1]}") from None
        say(f"{label} -> {first['url']} (open it in Foxglove or Lichtblick: Open connection, "
            "Foxglove WebSocket)")
        if args.port == 0:
            say(f"port {first['port']}")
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
                raw = memoryview(np.ascontiguousarray(frames).view(np.uint8))
                step = max(1, CHUNK_BYTES // frames.dtype.itemsize) * frames.dtype.itemsize
                try:
                    for at in range(0, len(raw), step):
                        await loop.sock_sendall(mine, raw[at : at + step])
                except OSError as exc:  # the server process is gone
                    errors.append(exc)
                    done.set()
                    return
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
        # the server process ending on its own (killed, crashed) ends its counters' stream:
        # that stops the command too, even when no frame comes to fail on its socket
        while not stop.is_set() and not done.is_set() and not task.done() and not reader.done():
            wait = 1.0 if deadline is None else min(1.0, deadline - time.monotonic())
            if wait <= 0:
                break
            waiters = {asyncio.ensure_future(stop.wait()), asyncio.ensure_future(done.wait())}
            await asyncio.wait({*waiters, task, reader}, timeout=wait,
                               return_when=asyncio.FIRST_COMPLETED)
            for w in waiters:
                w.cancel()
            stats = _source_stats(rx, sub)
            notices.check(stats)
            if view is not None:
                published = int(latest.get("frames_published", 0))
                view.title = (f"foxglove -> {first['url']} {published} frames published "
                              f"({published - last}/s), {latest.get('viewers', 0)} viewer(s)")
                view.update({**stats, "foxglove": dict(latest)})
                last = published
        done.set()
        task.cancel()  # a message is sent whole or not at all (SOCK_SEQPACKET)
        try:
            await task
        except asyncio.CancelledError:
            pass
        except Exception as exc:  # the source failed (a ZeroMQ envelope of another version...)
            errors.append(exc)
        source = (_source_stats(rx, sub), sub.stats())  # before the sockets close
    finally:
        mine.close()  # end of stream for the server process: it logs what it has, then exits
        try:
            await asyncio.wait_for(child.wait(), 30)
        except asyncio.TimeoutError:
            child.kill()
            await child.wait()
        if reader is not None:
            await reader
        if rx is not None:
            await rx.close()
        elif sub is not None:
            sub.close()
        notes.close(timeout=2.0)
    if latest.get("kind") != "final":
        errors.append(RuntimeError(f"the server process ended with status {child.returncode}"))
    final = _summary(*source, rx is not None, latest, received)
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
        raise Failure(f"serving failed: {errors[0]}")
    return 0


def _source_stats(rx: Any, sub: Any) -> dict:
    """``Receiver.stats()``-shaped stats of the source (a ZeroMQ subscription's converted)."""
    if rx is not None:
        return rx.stats()
    from .subscribe import as_receiver_stats

    return as_receiver_stats(sub.stats(), {})


def _summary(stats: dict, s: dict, ring: bool, served: dict, received: int) -> dict:
    """The final figures: the source's, what the subscription dropped, what was served."""
    if ring:  # a ring subscription: frames it skipped falling a full ring behind
        dropped = int(s.get("overrun_frames", 0)) + int(s.get("lost", 0))
    else:  # ZeroMQ: frames the publisher dropped for this subscriber
        dropped = int(s.get("dropped", 0))
    fx = {k: v for k, v in served.items() if k != "kind"}
    return {
        **stats,
        "frames_read": received,
        "frames_published": int(fx.get("frames_published", 0)),
        "messages_published": int(fx.get("messages_published", 0)),
        "frames_unviewed": int(fx.get("unviewed", 0)),
        "subscriber_dropped": dropped,
        "encode_cpu_s": fx.get("encode_cpu_s", 0.0),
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
        f"{s['frames_published']} frames published to {fx.get('url', '?')} "
        f"({s['messages_published']} messages, {fx.get('avatars', 0)} avatar(s)), "
        f"{s['frames_unviewed']} not viewed, {s['subscriber_dropped']} subscriber drops\n"
    )


def run(args: argparse.Namespace) -> int:
    from mocapstream.live import run as run_loop

    return run_loop(_main(args))


if __name__ == "__main__":
    if sys.argv[1:2] != ["--serve"]:
        sys.exit("usage: python -m mocapstream.cli.foxglove --serve FD HOST PORT BACKLOG ...")
    sys.exit(serve(sys.argv[2:]))

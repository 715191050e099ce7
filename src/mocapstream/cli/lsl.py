"""``mocapstream lsl``: receive a stream and open one Lab Streaming Layer outlet per avatar.

The wiring: receiver -> a ``block`` subscription (the receiver never waits for it; a reader
that falls further behind than ring + spill loses frames, and they are counted) -> one task
that pushes what it reads, per avatar one chunk (``lsl.outlet.Outlets``). docs/LSL.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from .record import add_source_arguments, install_stop_signals, resolve_skeleton, source_label

HELP = ("Receive a stream (UDP, TCP or ZeroMQ) and open a Lab Streaming Layer outlet per avatar "
        "(visible to the local network).")

LIVE = True  # runs until stopped: Ctrl-C is a normal end

EPILOG = (
    "LSL outlets are visible to every machine on the local network by design (LSL has no "
    "authentication). To restrict them, use liblsl's own config file (lsl_api.cfg: $LSLAPICFG, "
    "./lsl_api.cfg, ~/lsl_api/lsl_api.cfg or /etc/lsl_api/lsl_api.cfg), e.g. [multicast] "
    "ResolveScope = machine; mocapstream reads it and only adds a quiet log level when it has "
    "no [log] section. See docs/LSL.md."
)

#: Frames read from the subscription at most per push.
READ_BATCH = 4096
#: Pushes are at least this far apart: what arrives meanwhile goes out as one chunk per avatar
#: (a push per datagram costs liblsl and numpy more than the frame itself: at 10 x 240 Hz,
#: before the one-conversion push, a push every 4 ms took 38 % of a core, every 10 ms 24 %;
#: tools/bench_lsl.py); a sample waits at most this long before it is pushed, and its time
#: stamp is its receive time anyway.
CHUNK_INTERVAL_S = 0.010
#: On stop, frames the source already holds are still pushed, for at most this long.
DRAIN_S = 0.5


def _names(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from .contract import non_negative_float, positive_float, positive_int

    parser.epilog = EPILOG
    add_source_arguments(parser, zmq=True)
    parser.add_argument("--name", default="mocapstream", metavar="PREFIX",
                        help="stream name prefix: '<PREFIX> <avatar name or index>' "
                        "(default mocapstream)")
    parser.add_argument("--rate", type=positive_float, metavar="HZ",
                        help="nominal rate of the outlets (default: measured from the first "
                        "0.5 s of each avatar, whole Hz)")
    parser.add_argument("--fields", type=_names, metavar="LIST",
                        help="comma-separated per-segment fields to carry: lost, sensor_quat, "
                        "sensor_gyro, sensor_acce, joint_velo, joint_posi, bone_quat "
                        "(default all)")
    parser.add_argument("--segments", type=_names, metavar="LIST",
                        help="comma-separated segment names to carry, e.g. Hips,RightHand "
                        "(default all 59)")
    parser.add_argument("--max-buffered", type=positive_int, default=None, metavar="S",
                        help="seconds liblsl keeps for a consumer that falls behind (default 60)")
    parser.add_argument("--wait-consumer", type=non_negative_float, default=0.0, metavar="S",
                        help="hold a new outlet's frames until a consumer (LabRecorder) connects "
                        "or S seconds pass, so it gets the take from the first frame (default 0)")
    parser.add_argument("--frames", type=positive_int, metavar="N", help="stop after N frames")
    parser.add_argument("--duration", type=positive_float, metavar="S",
                        help="stop after S seconds")
    parser.add_argument("--json", action="store_true",
                        help="one JSON stats line a second (and a final one) on stdout")
    parser.add_argument("--quiet", action="store_true", help="no periodic stats")


def _loss(stats: dict) -> dict:
    """Gaps and drops of a source's stats (a Receiver or a ZeroMQ subscription)."""
    from mocapstream.capture.recorder import source_summary

    s = source_summary(stats)
    return {k: s.get(k) for k in ("gaps", "kernel_drops", "dropped_by_zeromq", "malformed")
            if s.get(k) is not None} | {"per_avatar": s.get("per_avatar", {})}


async def _main(args: argparse.Namespace) -> int:
    import asyncio

    from mocapstream import __version__
    from mocapstream.capture.recorder import source_names
    from mocapstream.lsl.channels import Layout
    from mocapstream.lsl.outlet import MAX_BUFFERED_S, Outlets
    from mocapstream.skeleton import get as get_skeleton

    from .contract import Failure, UsageError

    zmq_source = getattr(args, "zmq", None)
    from ._common import curve_client_kwargs

    curve = curve_client_kwargs(args)  # a half-given pair is a usage error before anything
    from .record import udp_sender_filter

    udp_sender_filter(args)  # and so is --allow-from beside another source
    if not zmq_source:
        resolve_skeleton(args)
    skeleton = get_skeleton(args.skeleton or "axis-studio")
    try:
        layout = Layout.select(args.fields, args.segments, skeleton)
    except ValueError as exc:
        raise UsageError(str(exc), "see 'mocapstream lsl --help'") from None
    label = source_label(args)
    names: dict[int, str] = {}
    # a ZeroMQ publisher's receive stamps are its machine's clock: on this machine (loopback,
    # ipc) they are ours; from another machine they are mapped onto ours as they are read
    # (lsl.clock.RemoteClock: their spacing kept, anchored at the least delayed read)
    remote_clock = None
    if zmq_source:
        from mocapstream.lsl.clock import RemoteClock
        from mocapstream.zmq.publisher import _is_loopback_url

        if not (zmq_source.startswith(("ipc://", "inproc://")) or _is_loopback_url(zmq_source)):
            remote_clock = RemoteClock()
    outlets = Outlets(
        layout, prefix=args.name, source=label,
        wire_format="mocapstream-zmq" if zmq_source else args.format,
        rate=args.rate, max_buffered=args.max_buffered or MAX_BUFFERED_S,
        names=lambda a: names.get(a, ""),
        software=f"mocapstream {__version__}", wait_consumer=args.wait_consumer,
    )
    stop = asyncio.Event()
    install_stop_signals(stop)
    started = time.monotonic()
    deadline = None if args.duration is None else started + args.duration
    counts = {"frames": 0, "dropped_by_outlet": 0}
    ended = asyncio.Event()

    async def run_with(source: Any, stats: Any) -> dict:
        from .notices import Notices

        print(f"mocapstream lsl: {label} -> LSL outlets '{args.name} <avatar>' "
              f"({len(layout)} channels; visible to the local network)", file=sys.stderr,
              flush=True)
        notices = Notices("lsl", label, wire_format=args.format)

        def on_new_avatar() -> None:
            names.update(source_names(stats()))

        task = asyncio.ensure_future(pump(source, outlets, counts, stop, ended,
                                          limit=args.frames, on_new_avatar=on_new_avatar,
                                          known=names, remote_clock=remote_clock))
        try:
            while not stop.is_set() and not ended.is_set():
                wait = 1.0 if deadline is None else min(1.0, deadline - time.monotonic())
                if wait <= 0:
                    break
                waiters = [asyncio.ensure_future(stop.wait()), asyncio.ensure_future(ended.wait())]
                await asyncio.wait(waiters, timeout=wait, return_when=asyncio.FIRST_COMPLETED)
                for w in waiters:
                    w.cancel()
                st = stats()
                notices.check(st)
                names.update(source_names(st))
                if not args.quiet:
                    _progress(args, _body(outlets, counts, st))
        finally:
            signalled = stop.is_set()  # Ctrl-C / SIGTERM: end now, no waiting for consumers
            stop.set()
            await task  # it pushes what the source still holds, then ends
        # frames still held (rate being measured, or waiting for a consumer) go out now
        await asyncio.to_thread(outlets.flush, wait=not signalled)
        return _body(outlets, counts, stats())

    try:
        if zmq_source:
            from mocapstream.zmq import subscribe

            async with subscribe(zmq_source, **curve) as sub:
                body = await run_with(sub, sub.stats)
        else:
            from mocapstream import Receiver
            from mocapstream.capture.pose_records import FrameRecords

            from .record import receiver_kwargs

            try:
                rx = Receiver(**receiver_kwargs(args))
            except ValueError as exc:
                raise UsageError(str(exc)) from None
            # subscribed before the socket opens: the first frame is pushed too
            sub = FrameRecords(rx.subscribe(policy="block"), skeleton=args.skeleton,
                               rotation_order=args.rotation_order)
            try:
                try:
                    await rx.start()
                except OSError as exc:
                    from .contract import describe

                    raise Failure(f"cannot receive from {label}: {describe(exc)[1]}") from None
                body = await run_with(sub, rx.stats)
            finally:
                await rx.close()
    finally:
        outlets.close()
    body["duration_s"] = round(time.monotonic() - started, 3)
    if args.json:
        from .report import json_line

        print(json_line("lsl", "summary", body), end="", flush=True)
    else:
        print(_human(body), file=sys.stderr, flush=True)
    return 0


async def pump(source: Any, outlets: Any, counts: dict, stop: Any, ended: Any, *,
               limit: int | None = None, on_new_avatar: Any = None,
               known: dict | None = None, remote_clock: Any = None) -> None:
    """Read what arrived, push it, at most every CHUNK_INTERVAL_S: under load the reads (and
    chunks) grow, up to READ_BATCH frames. Frames the reader lost because it fell further
    behind than ring + spill (``SubscriberOverrun``) are counted in
    ``counts["dropped_by_outlet"]``, never silent; ``counts["frames"]`` counts those read.
    Once ``stop`` is set, what the source already holds is still pushed (for up to DRAIN_S).
    ``remote_clock``: the source's receive stamps are another machine's, mapped as read."""
    import asyncio

    from mocapstream.live.subscription import SubscriberOverrun

    loop = asyncio.get_running_loop()
    pushed_at = 0.0
    drain_until = None
    try:
        while True:
            if stop.is_set() and drain_until is None:
                drain_until = loop.time() + DRAIN_S
            if drain_until is None:
                early = pushed_at + CHUNK_INTERVAL_S - loop.time()
                if early > 0:
                    await asyncio.sleep(early)
            elif loop.time() >= drain_until:
                break
            want = READ_BATCH
            if limit is not None:
                want = min(want, limit - counts["frames"])
                if want <= 0:
                    break
            try:
                batch = await source.read(want, timeout=0.25 if drain_until is None else 0.001)
            except TimeoutError:
                if drain_until is not None:
                    break  # stopped, and nothing more had arrived
                await asyncio.to_thread(outlets.poll)
                continue
            except SubscriberOverrun as exc:
                counts["dropped_by_outlet"] += exc.lost
                continue
            if not len(batch):
                break
            if remote_clock is not None:  # as read, before any wait: the least delay
                batch = batch.copy()
                batch["recv_mono_ns"] = remote_clock.map(batch["recv_mono_ns"],
                                                         time.monotonic_ns())
            counts["frames"] += len(batch)
            if on_new_avatar is not None and known is not None and (
                    int(batch["avatar"][0]) not in known or int(batch["avatar"][-1]) not in known):
                on_new_avatar()  # on the loop, not in the thread
            # off the loop (liblsl copies; creating an outlet takes tens of ms): the receiver
            # goes on reading meanwhile, the next read takes what came
            await asyncio.to_thread(outlets.push, batch)
            pushed_at = loop.time()
    finally:
        ended.set()


def _body(outlets: Any, counts: dict, stats: dict) -> dict:
    lsl = outlets.stats()
    loss = _loss(stats)
    per = {}
    for a, o in lsl["per_avatar"].items():
        src = loss["per_avatar"].get(a, {})
        per[a] = {"frames": o["frames"], "name": o["name"], "rate_hz": o["rate_hz"],
                  "gaps": int(src.get("gaps", 0) or 0), "pushed": o["pushed"],
                  "pending": o["pending"], "source_id": o["source_id"],
                  "consumers": o["consumers"],
                  "pushed_without_consumer": o["pushed_without_consumer"]}
    body = {
        "frames": counts["frames"],
        "pushed": lsl["pushed"],
        "pending": lsl["pending"],
        "dropped_by_outlet": counts["dropped_by_outlet"],
        "pushed_without_consumer": lsl["pushed_without_consumer"],
        "gaps": int(loss.get("gaps", 0) or 0),
        "outlets": lsl["outlets"],
        "channels": lsl["channels"],
        "chunks": lsl["chunks"],
        "max_buffered_s": lsl["max_buffered_s"],
        "clock": lsl["clock"],
        "per_avatar": per,
    }
    for key in ("kernel_drops", "dropped_by_zeromq"):
        if loss.get(key):
            body[key] = loss[key]
    return body


def _progress(args: argparse.Namespace, body: dict) -> None:
    from mocapstream.live.line_writer import write_bounded

    if args.json:
        from .report import json_line

        write_bounded(sys.stdout, json_line("lsl", "progress", body), timeout=0.5)
        return
    text = (f"lsl: {body['frames']:,} frames, {body['pushed']:,} pushed to {body['outlets']} "
            f"outlet(s), gaps {body['gaps']:,}, dropped {body['dropped_by_outlet']:,}\n")
    write_bounded(sys.stderr, text, timeout=0.5)


def _human(body: dict) -> str:
    lines = [
        f"lsl: {body['frames']:,} frames received, {body['pushed']:,} pushed to "
        f"{body['outlets']} outlet(s) in {body['duration_s']} s; gaps {body['gaps']:,}, "
        f"dropped before the outlet {body['dropped_by_outlet']:,}, pushed while no consumer "
        f"was connected {body['pushed_without_consumer']:,}"
    ]
    for a, p in body["per_avatar"].items():
        lines.append(f"  avatar {a} {p['name']!r}: {p['frames']:,} frames, {p['rate_hz']:g} Hz, "
                     f"gaps {p['gaps']:,}, source_id {p['source_id']!r}")
    if body["dropped_by_outlet"]:
        lines.append(f"INCOMPLETE: {body['dropped_by_outlet']:,} frames arrived but the outlet "
                     "did not keep up and skipped them.")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from mocapstream.live import run as run_loop
    from mocapstream.lsl._pylsl import load

    load("mocapstream lsl")  # before a socket opens: a missing extra is a one-line hint
    return run_loop(_main(args))


async def _listen_lsl(args: argparse.Namespace) -> int:
    """``listen --lsl``: the view of ``listen`` over an LSL stream taken by the inlet."""
    import asyncio

    from mocapstream.lsl.inlet import Inlet

    from ._common import live_view, report_output
    from .subscribe import as_receiver_stats

    stop = asyncio.Event()
    install_stop_signals(stop)
    started = time.monotonic()
    loop = asyncio.get_running_loop()
    view = live_view(sys.stdout if args.json else sys.stderr, json_lines=args.json,
                     command="listen", on_broken=lambda: loop.call_soon_threadsafe(stop.set))
    state = {"last": {}, "t": started}

    def snapshot(inlet: Inlet) -> dict:
        stats = inlet.stats()
        now = time.monotonic()
        dt = max(now - state["t"], 1e-9)
        avatars = stats["avatars"]
        rates = {a: (s["received"] - state["last"].get(a, 0)) / dt for a, s in avatars.items()}
        state["last"], state["t"] = {a: s["received"] for a, s in avatars.items()}, now
        out = as_receiver_stats({**stats, "received": inlet.received,
                                 "url": f"lsl {inlet.stream_name!r}",
                                 "elapsed_s": round(now - started, 3)}, rates)
        for a, s in avatars.items():
            out["streams"][a]["lost_pct"] = s["lost_pct"]
            out["streams"][a]["numbered"] = stats["lsl"]["frame_numbers"]
        return out

    async with Inlet(args.lsl) as inlet:
        total = 0
        next_report = started + args.interval
        while not stop.is_set():
            now = time.monotonic()
            if args.duration is not None and now - started >= args.duration:
                break
            if args.frames is not None and total >= args.frames:
                break
            if now >= next_report:
                view.update(snapshot(inlet))
                next_report = now + args.interval
            try:
                batch = await inlet.read(4096, timeout=min(0.25, max(next_report - now, 0.01)))
            except TimeoutError:
                continue
            if not len(batch):
                break
            total += len(batch)
        final = snapshot(inlet)
    view.final(final)
    report_output("listen", view, what="stdout" if args.json else "stderr")
    return 0


def listen_lsl(args: argparse.Namespace) -> int:
    from mocapstream.live import run as run_loop
    from mocapstream.lsl._pylsl import load

    load("listen --lsl")
    return run_loop(_listen_lsl(args))

#!/usr/bin/env python
"""Benchmark the live receiver against baselines, all measured in the same run.

A sender in a separate process (multiprocessing, spawn) sends real Calc PNS packets (5,256
bytes, full body, every field) over loopback UDP, paced at a given rate or as fast as it can.
The receiving side, in this process, is one of:

- ``mocapstream``: ``Receiver`` (its one receive path into the rings, stats, one ``ring``
  subscriber reading batches in a task), on uvloop and on the stock asyncio loop, and on
  uvloop with a sender filter (``sources=``, the CLI's ``--allow-from``; the sender allowed);
- ``blocking recv_into``: a bare blocking ``sock.recv_into`` loop into one preallocated buffer,
  "decoding" each datagram as ``np.frombuffer`` views (no copy) - the practical single-thread
  Python limit;
- ``blocking + decode_into``: the same loop calling the codec's per-frame ``calc.decode_into``
  into one preallocated record (what a receiver without batched decoding pays);
- ``uvloop DatagramProtocol``: uvloop's plain protocol, same ``np.frombuffer`` views.

Every receiver gets the same SO_RCVBUF (8 MiB asked). Figures printed:

1. ramp: the highest paced rate with zero loss (rates step up until a step loses frames; a step
   is ``--step`` seconds of packets). Loss = packets sent - frames delivered to the subscriber /
   handler.
2. flood: the sender at full speed; frames delivered per second and the share delivered.
3. 960 frames/s (4 performers at 240 Hz, four datagrams per 1/240 s tick) for ``--latency-s``
   seconds: p50 / p99 latency and the receiving process's CPU share.

Latency is sender-stamp to delivery: before each ``sendto`` the sender writes its
``time.monotonic_ns()`` (CLOCK_MONOTONIC, the same clock in both processes on Linux) into a
shared-memory table at index ``frame * 4 + avatar``; the receiver looks the stamp up by the
decoded frame number and avatar when the frame reaches the subscriber (or the baseline's
handler). The packets stay genuine Calc frames: nothing is hidden in the name or the padding.

Run: ``python tools/bench_receiver.py`` (about a minute); ``--quick`` for a short smoke run;
``--appear 10`` instead measures ten performers appearing at once (stream creation on the loop).

Every figure is printed as min / median over ``--repeat N`` runs, then the receiver's ratios
to the bare ``recv_into`` loop of the same runs and the receiver's goals (lossless rate
>= 0.8x the bare loop, CPU per frame <= 2x, p99 < 300 us and CPU < 2 % of a core at 960
frames/s), each said met or NOT met. A shared machine moves single figures by 2x: compare the
rows of one run, and the baselines' own change between runs tells the noise.

Old code side by side: ``--compare-commit SHA`` checks SHA out into a temporary detached
worktree, runs its ``tools/bench_receiver.py`` with this Python and the same options (once per
repeat, alternating with this code) and prints its figures and the change of each (a fall of
more than 10 % is marked). By hand, the same with two worktrees::

    git worktree add --detach /tmp/old-rx SHA
    python /tmp/old-rx/tools/bench_receiver.py --json   # its own src/ goes first on sys.path
    python tools/bench_receiver.py --json
    git worktree remove /tmp/old-rx
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import resource
import socket
import struct
import sys
import time
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from mocapstream.codecs import calc
from mocapstream.live import Receiver
from mocapstream.live.loop import loop_factory, uvloop_available
from mocapstream.record import FRAME_DTYPE

RCVBUF = 8 << 20
AVATARS_960 = 4
RATE_960 = 240.0

# --- sender process --------------------------------------------------------------------------


def _template() -> bytes:
    from mocapstream.synth import generate

    return calc.encode(generate(1, 240.0, seed=1, lost_bursts=False)[0])


def sender_main(conn, shm_name: str | None) -> None:
    """Serve commands: ("paced", port, count, rate, avatars, first) / ("flood", ...) / None."""
    template = bytearray(_template())
    stamps = None
    shm = None
    if shm_name:
        shm = shared_memory.SharedMemory(name=shm_name)
        stamps = np.ndarray((shm.size // 8,), dtype=np.int64, buffer=shm.buf)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
    pack = struct.Struct("<I").pack_into
    mono = time.monotonic_ns
    while True:
        cmd = conn.recv()
        if cmd is None:
            break
        mode, port, count, rate, avatars, first, stamp = cmd
        dest = ("127.0.0.1", port)
        sendto = sock.sendto
        t0 = time.perf_counter()
        sent = 0
        ticks = count // avatars
        period = 0.0 if mode == "flood" else 1.0 / (rate / avatars)
        for tick in range(ticks):
            frame = first + tick
            if period:
                target = t0 + tick * period
                delay = target - time.perf_counter()
                if delay > 0.0005:
                    time.sleep(delay - 0.0002)
                while time.perf_counter() < target:
                    pass
            pack(template, 46, frame & 0xFFFFFFFF)
            for a in range(avatars):
                pack(template, 10, a)
                if stamp:
                    stamps[frame * avatars + a] = mono()
                try:
                    sendto(template, dest)
                    sent += 1
                except OSError:  # ENOBUFS under flood: not sent, not counted
                    pass
        elapsed = time.perf_counter() - t0
        conn.send((sent, elapsed))
    sock.close()
    if shm is not None:
        del stamps
        shm.close()


class Sender:
    def __init__(self, stamp_slots: int) -> None:
        ctx = mp.get_context("spawn")
        self.shm = shared_memory.SharedMemory(create=True, size=8 * stamp_slots)
        self.stamps = np.ndarray((stamp_slots,), dtype=np.int64, buffer=self.shm.buf)
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=sender_main, args=(child, self.shm.name), daemon=True)
        self.proc.start()

    def start(self, mode, port, count, rate, avatars=1, first=0, stamp=False) -> None:
        self.conn.send((mode, port, count, rate, avatars, first, stamp))

    def close(self) -> None:
        self.conn.send(None)
        self.proc.join(5)
        if self.proc.is_alive():
            self.proc.kill()
        del self.stamps
        self.shm.close()
        self.shm.unlink()


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def pct(values: list[float] | np.ndarray, q: float) -> float | None:
    if len(values) == 0:
        return None
    return float(np.percentile(np.asarray(values), q))


# --- receivers under test ----------------------------------------------------------------------


class MocapstreamTarget:
    """Receiver + one ring subscriber; runs its own event loop (uvloop or asyncio)."""

    def __init__(self, use_uvloop: bool, sources: list[str] | None = None) -> None:
        self.use_uvloop = use_uvloop
        self.sources = sources
        self.name = "mocapstream/" + ("uvloop" if use_uvloop else "asyncio")
        if sources is not None:  # --allow-from: recvfrom_into and a verdict per datagram
            self.name += " allow-from"

    def run(self, sender: Sender, plan: list) -> list[dict]:
        factory = loop_factory(self.use_uvloop)
        with asyncio.Runner(loop_factory=factory) as runner:
            return runner.run(self._main(sender, plan))

    async def _main(self, sender: Sender, plan: list) -> list[dict]:
        results = []
        # the four performers' rings exist before the run, as they would after the first
        # second of a real session (a new avatar's ring costs a few ms once)
        async with Receiver(
            udp=("127.0.0.1", 0), rcvbuf=RCVBUF, preallocate=range(AVATARS_960),
            sources=self.sources,
        ) as rx:
            port = rx.bound_address[1]
            for step in plan:
                sub = rx.subscribe("ring")
                state = {"n": 0, "lat": []}
                stamps = sender.stamps
                lat = step.get("latency")

                async def reader(sub=sub, state=state, stamps=stamps, lat=lat) -> None:
                    while True:
                        frames = await sub.read(4096)
                        if not len(frames):
                            return
                        state["n"] += len(frames)
                        if lat:
                            now = time.monotonic_ns()
                            idx = frames["frame"] * AVATARS_960 + frames["avatar"]
                            state["lat"].extend((now - stamps[idx]).tolist())

                task = asyncio.create_task(reader())
                base = rx.stats()["receiver"]["udp"]["datagrams"]
                c0, w0 = cpu_s(), time.perf_counter()
                sender.start(step["mode"], port, step["count"], step["rate"],
                             step.get("avatars", 1), step.get("first", 0), bool(lat))
                sent, elapsed = await self._sender_done(sender)
                await self._settle(lambda st=state: st["n"], sent)
                wall = time.perf_counter() - w0
                cpu = cpu_s() - c0
                s = sub.stats()
                sub.close()
                task.cancel()
                rx_stats = rx.stats()
                results.append(
                    {
                        "sent": sent,
                        "send_s": elapsed,
                        "delivered": state["n"],
                        "datagrams": rx_stats["receiver"]["udp"]["datagrams"] - base,
                        "overrun_frames": s["overrun_frames"],
                        "malformed": rx_stats["receiver"]["malformed_total"],
                        "cpu_share": cpu / wall,
                        "cpu_s": cpu,
                        "lat_us": np.asarray(state["lat"]) / 1e3,
                        "recv_to_delivery": rx_stats["streams"].get(0, {}).get("latency"),
                    }
                )
        return results

    @staticmethod
    async def _sender_done(sender: Sender) -> tuple[int, float]:
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        fd = sender.conn.fileno()
        loop.add_reader(fd, lambda: fut.done() or fut.set_result(None))
        try:
            await fut
        finally:
            loop.remove_reader(fd)
        return sender.conn.recv()

    @staticmethod
    async def _settle(count, expected: int) -> None:
        """Until everything sent arrived, or nothing new for 200 ms."""
        last, quiet = -1, 0.0
        while count() < expected and quiet < 0.2:
            await asyncio.sleep(0.02)
            n = count()
            quiet = quiet + 0.02 if n == last else 0.0
            last = n


def _socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF)
    sock.bind(("127.0.0.1", 0))
    return sock


HEADER_WORDS = struct.Struct("<II32xI")  # DataCount, AvatarIndex, FrameIndex at offset 6


def view_decode(data, rec) -> tuple[int, int]:
    """The baselines' decode: zero-copy views of header words and payload, like a frombuffer
    parser would take; returns (avatar, frame) for the latency lookup."""
    np.frombuffer(data, np.uint32, 1298, 64)
    _, avatar, frame = HEADER_WORDS.unpack_from(data, 6)
    return avatar, frame


def codec_decode(data, rec) -> tuple[int, int]:
    calc.decode_into(data, rec)
    return int(rec["avatar"][0]), int(rec["frame"][0])


class BlockingTarget:
    def __init__(self, decode: str = "view") -> None:
        self.decode = view_decode if decode == "view" else codec_decode
        self.name = "blocking recv_into" + ("" if decode == "view" else " + decode_into")

    def run(self, sender: Sender, plan: list) -> list[dict]:
        sock = _socket()
        port = sock.getsockname()[1]
        buf = bytearray(65536)
        mv = memoryview(buf)
        rec = np.zeros(1, FRAME_DTYPE)
        decode = self.decode
        results = []
        try:
            for step in plan:
                lat_on = bool(step.get("latency"))
                stamps = sender.stamps
                lats: list[int] = []
                n_recv = 0
                c0, w0 = cpu_s(), time.perf_counter()
                sender.start(step["mode"], port, step["count"], step["rate"],
                             step.get("avatars", 1), step.get("first", 0), lat_on)
                sent = None
                sock.settimeout(0.2)
                recv_into = sock.recv_into
                mono = time.monotonic_ns
                while True:
                    try:
                        n = recv_into(buf)
                    except TimeoutError:
                        if sent is None and sender.conn.poll():
                            sent, elapsed = sender.conn.recv()
                        if sent is not None:
                            break
                        continue
                    avatar, frame = decode(mv[:n], rec)
                    n_recv += 1
                    if lat_on:
                        lats.append(mono() - int(stamps[frame * AVATARS_960 + avatar]))
                    if sent is None and n_recv % 1024 == 0 and sender.conn.poll():
                        sent, elapsed = sender.conn.recv()
                wall = time.perf_counter() - w0 - 0.2  # minus the final quiet timeout
                results.append({
                    "sent": sent, "send_s": elapsed, "delivered": n_recv, "datagrams": n_recv,
                    "overrun_frames": 0, "malformed": 0,
                    "cpu_share": (cpu_s() - c0) / wall, "cpu_s": cpu_s() - c0,
                    "lat_us": np.asarray(lats) / 1e3,
                })
        finally:
            sock.close()
        return results


class UvloopProtocolTarget:
    name = "uvloop DatagramProtocol"

    def run(self, sender: Sender, plan: list) -> list[dict]:
        import uvloop

        with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
            return runner.run(self._main(sender, plan))

    async def _main(self, sender: Sender, plan: list) -> list[dict]:
        loop = asyncio.get_running_loop()
        rec = np.zeros(1, FRAME_DTYPE)
        state = {"n": 0, "lat": [], "on": False}
        stamps = sender.stamps
        mono = time.monotonic_ns

        class Proto(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr) -> None:
                avatar, frame = view_decode(data, rec)
                state["n"] += 1
                if state["on"]:
                    state["lat"].append(mono() - int(stamps[frame * AVATARS_960 + avatar]))

        sock = _socket()
        port = sock.getsockname()[1]
        transport, _ = await loop.create_datagram_endpoint(Proto, sock=sock)
        results = []
        try:
            for step in plan:
                state.update(n=0, lat=[], on=bool(step.get("latency")))
                c0, w0 = cpu_s(), time.perf_counter()
                sender.start(step["mode"], port, step["count"], step["rate"],
                             step.get("avatars", 1), step.get("first", 0), state["on"])
                sent, elapsed = await MocapstreamTarget._sender_done(sender)
                await MocapstreamTarget._settle(lambda: state["n"], sent)
                wall = time.perf_counter() - w0
                results.append({
                    "sent": sent, "send_s": elapsed, "delivered": state["n"],
                    "datagrams": state["n"], "overrun_frames": 0, "malformed": 0,
                    "cpu_share": (cpu_s() - c0) / wall, "cpu_s": cpu_s() - c0,
                    "lat_us": np.asarray(state["lat"]) / 1e3,
                })
        finally:
            transport.close()
        return results


# --- the run -----------------------------------------------------------------------------------


def ramp(target, sender: Sender, rates: list[int], step_s: float, tries: int = 1) -> dict:
    """Step the paced rate up until a step loses frames in each of ``tries`` attempts (a shared
    machine stalls a process now and then: a retry tells a stall from a limit)."""
    best, steps = 0, []
    for rate in rates:
        count = int(rate * step_s)
        tried = 0
        while tried < max(1, tries):
            tried += 1
            (r,) = target.run(sender, [{"mode": "paced", "count": count, "rate": rate}])
            lost = r["sent"] - r["delivered"]
            if lost <= 0 and not r["malformed"]:
                break
        achieved = r["sent"] / r["send_s"] if r["send_s"] else 0.0
        steps.append({"rate": rate, "achieved": round(achieved), "sent": r["sent"],
                      "lost": lost, "overrun_frames": r["overrun_frames"], "tries": tried,
                      "cpu_us_per_frame": round(1e6 * r["cpu_s"] / max(1, r["delivered"]), 2)})
        if lost > 0 or r["malformed"]:
            break
        best = max(best, round(min(rate, achieved)))
        if achieved < 0.9 * rate:  # the sender cannot go faster: stop here
            steps[-1]["sender_limited"] = True
            break
    return {"lossless_fps": best, "steps": steps,
            "cpu_us_per_frame": steps[0]["cpu_us_per_frame"] if steps else None}


def flood(target, sender: Sender, count: int) -> dict:
    (r,) = target.run(sender, [{"mode": "flood", "count": count, "rate": 0}])
    return {
        "sent": r["sent"],
        "send_fps": round(r["sent"] / r["send_s"]),
        "delivered": r["delivered"],
        "delivered_share": round(r["delivered"] / max(1, r["sent"]), 4),
        "delivered_fps": round(r["delivered"] / r["send_s"]),
    }


def at_960(target, sender: Sender, seconds: float) -> dict:
    count = int(RATE_960 * seconds) * AVATARS_960
    (r,) = target.run(sender, [{"mode": "paced", "count": count, "rate": RATE_960 * AVATARS_960,
                                "avatars": AVATARS_960, "latency": True}])
    lat = r["lat_us"]
    out = {
        "sent": r["sent"], "delivered": r["delivered"],
        "p50_us": round(pct(lat, 50), 1) if len(lat) else None,
        "p99_us": round(pct(lat, 99), 1) if len(lat) else None,
        "cpu_pct": round(100 * r["cpu_share"], 1),
    }
    if r.get("recv_to_delivery"):
        out["recv_to_delivery_p50_us"] = r["recv_to_delivery"]["p50_us"]
        out["recv_to_delivery_p99_us"] = r["recv_to_delivery"]["p99_us"]
    return out


def appear(avatars: int, rounds: int) -> dict:
    """Performers appearing at once, without sockets: the receive path's time for the first frame
    of ``avatars`` new streams (each creates its ring) against the next frame of the same
    streams; and the first pass through the new rings (pages faulted in as they fill) against the
    second pass, per frame, ``avatars`` interleaved, a receive batch every 6 ticks. The receivers
    are kept until the end so every ring gets fresh pages, as in a long-running process."""
    template = bytearray(_template())
    pack = struct.Struct("<I").pack_into

    def tick(frame: int) -> list[bytes]:
        out = []
        for a in range(avatars):
            pack(template, 10, a)
            pack(template, 46, frame & 0xFFFFFFFF)
            out.append(bytes(template))
        return out

    keep, new_ms, known_ms, first_us, later_us = [], [], [], [], []
    clock = time.perf_counter_ns
    for _ in range(rounds):
        r = Receiver(udp=("127.0.0.1", 0), preallocate=())  # never started: sink called directly
        keep.append(r)
        sink, end_batch = r.feed, r.end_batch

        def feed(packets: list[bytes], sink=sink, end_batch=end_batch) -> int:
            t0 = clock()
            for pkt in packets:
                sink(pkt, len(pkt), 1, 1)
            end_batch()
            return clock() - t0

        new_ms.append(feed(tick(0)) / 1e6)
        known_ms.append(feed(tick(1)) / 1e6)
        frame = 2
        for out in (first_us, later_us):
            ns = 0
            stop = frame + r.capacity - 2
            while frame < stop:
                batch = [p for f in range(frame, min(frame + 6, stop)) for p in tick(f)]
                frame = min(frame + 6, stop)
                ns += feed(batch)
            out.append(ns / 1e3 / ((r.capacity - 2) * avatars))
    med = lambda xs: round(sorted(xs)[len(xs) // 2], 2)  # noqa: E731
    return {"avatars": avatars, "rounds": rounds, "capacity": keep[0].capacity,
            "new_streams_ms": med(new_ms), "known_streams_ms": med(known_ms),
            "max_new_streams_ms": round(max(new_ms), 2),
            "first_pass_us_per_frame": med(first_us), "later_pass_us_per_frame": med(later_us)}


#: (key, label, how to read it from a target's results, +1 when higher is better)
FIGURES = [
    ("lossless_fps", "lossless fps", lambda r: r["ramp"]["lossless_fps"], +1),
    ("cpu_us_per_frame", "CPU us/frame", lambda r: r["ramp"]["cpu_us_per_frame"], -1),
    ("flood_fps", "flood fps", lambda r: r["flood"]["delivered_fps"], +1),
    ("flood_kept_pct", "flood kept %", lambda r: 100 * r["flood"]["delivered_share"], +1),
    ("p50_us", "p50 us", lambda r: r["960fps"]["p50_us"], -1),
    ("p99_us", "p99 us", lambda r: r["960fps"]["p99_us"], -1),
    ("cpu_pct", "CPU %", lambda r: r["960fps"]["cpu_pct"], -1),
]
BARE = "blocking recv_into"


def _figure(runs: list[dict], name: str, read) -> tuple[float | None, float | None]:
    """(min, median) of one figure of one receiver over the repeated runs."""
    values = []
    for run in runs:
        if name in run:
            try:
                v = read(run[name])
            except (KeyError, TypeError):
                v = None
            if v is not None:
                values.append(float(v))
    if not values:
        return None, None
    values.sort()
    return values[0], values[len(values) // 2]


def _fmt(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v:.0f}" if abs(v) >= 1000 else f"{v:.3g}"


def summarise(runs: list[dict]) -> dict:
    """Per receiver and figure: min and median over the runs."""
    names = list(dict.fromkeys(n for run in runs for n in run))
    return {n: {key: _figure(runs, n, read) for key, _, read, _ in FIGURES} for n in names}


def goals(summary: dict, ours: str) -> list[tuple[str, float | None, str, bool]]:
    """The receiver's goals as same-run ratios against the bare loop (medians):
    (what, value, target, met)."""
    me, bare = summary.get(ours, {}), summary.get(BARE, {})
    out = []

    def ratio(key: str) -> float | None:
        a, b = me.get(key, (None, None))[1], bare.get(key, (None, None))[1]
        return None if a is None or not b else a / b

    r = ratio("lossless_fps")
    out.append(("lossless rate / bare loop", r, ">= 0.8x", r is not None and r >= 0.8))
    r = ratio("cpu_us_per_frame")
    out.append(("CPU per frame / bare loop", r, "<= 2x", r is not None and r <= 2.0))
    v = me.get("p99_us", (None, None))[1]
    out.append(("p99 at 960 fps (us)", v, "< 300", v is not None and v < 300))
    v = me.get("cpu_pct", (None, None))[1]
    out.append(("CPU at 960 fps (% of a core)", v, "< 2", v is not None and v < 2.0))
    return out


def print_summary(summary: dict, title: str) -> None:
    print(title)
    print(f"{'receiver':<34}" + "".join(f"{label:>18}" for _, label, _, _ in FIGURES))
    for name, figs in summary.items():
        cells = [f"{_fmt(lo)} / {_fmt(med)}" for lo, med in figs.values()]
        print(f"{name:<34}" + "".join(f"{c:>18}" for c in cells))


def compare_commit(sha: str, passthrough: list[str]) -> dict | None:
    """Run the bench of commit ``sha`` from a detached worktree (made under a temporary
    directory, removed afterwards) with this Python, ``--json``; its per-run results."""
    import subprocess
    import tempfile

    repo = Path(__file__).resolve().parents[1]
    tmp = Path(tempfile.mkdtemp(prefix="bench-rx-"))
    tree = tmp / "tree"
    subprocess.run(["git", "-C", str(repo), "worktree", "add", "--detach", str(tree), sha],
                   check=True, capture_output=True)
    try:
        proc = subprocess.run([sys.executable, str(tree / "tools" / "bench_receiver.py"),
                               *passthrough, "--json"], capture_output=True, text=True)
        if proc.returncode != 0:
            print(proc.stderr[-2000:], file=sys.stderr)
            return None
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
        if not lines:
            return None
        data = json.loads(lines[-1])
        return data.get("runs", [data]) if isinstance(data, dict) else None
    finally:
        subprocess.run(["git", "-C", str(repo), "worktree", "remove", "--force", str(tree)],
                       capture_output=True)
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="a short smoke run (~20 s)")
    p.add_argument("--step", type=float, default=0.4, help="seconds of packets per ramp step")
    p.add_argument("--tries", type=int, default=2,
                   help="attempts per ramp step before it counts as lossy (default 2)")
    p.add_argument("--latency-s", type=float, default=4.0, help="seconds at 960 frames/s")
    p.add_argument("--flood", type=int, default=100_000, help="packets in the flood test")
    p.add_argument("--no-asyncio", action="store_true",
                   help="skip mocapstream on the stock asyncio loop")
    p.add_argument("--json", action="store_true", help="also print all figures as JSON")
    p.add_argument("--only", metavar="NAME", help="run only receivers whose name contains this")
    p.add_argument("--skip-ramp", action="store_true", help="only the flood and 960 fps runs")
    p.add_argument("--repeat", type=int, default=1, metavar="N",
                   help="run every receiver N times (interleaved) and report min / median")
    p.add_argument("--compare-commit", metavar="SHA",
                   help="also run commit SHA's bench (a detached worktree, this Python, the "
                   "same options), alternating with this one --repeat times, and print both "
                   "side by side with the change of each figure")
    p.add_argument("--appear", type=int, metavar="N", default=0,
                   help="instead: the cost of N performers appearing at once (new streams), "
                   "and of the new rings' first pass, without sockets (a few seconds)")
    args = p.parse_args(argv)
    if args.appear:
        res = appear(args.appear, 3 if args.quick else 5)
        print(f"bench_receiver --appear: {res['avatars']} new performers at once, ring capacity "
              f"{res['capacity']}, median of {res['rounds']} rounds")
        print(f"first frame of each (creates the streams): {res['new_streams_ms']} ms "
              f"(max {res['max_new_streams_ms']}); next frame of each: "
              f"{res['known_streams_ms']} ms; ratio "
              f"{res['new_streams_ms'] / max(1e-6, res['known_streams_ms']):.1f}x")
        print(f"first pass through the new rings: {res['first_pass_us_per_frame']} us/frame; "
              f"second pass: {res['later_pass_us_per_frame']} us/frame; ratio "
              f"{res['first_pass_us_per_frame'] / max(1e-6, res['later_pass_us_per_frame']):.2f}x")
        if args.json:
            print(json.dumps(res))
        return 0
    passthrough = [a for a in (argv if argv is not None else sys.argv[1:])]
    if args.compare_commit:  # the old bench gets the same options, one run per call
        skip = {"--compare-commit", "--repeat", "--json"}
        out, it = [], iter(passthrough)
        for a in it:
            key = a.split("=", 1)[0]
            if key in skip:
                if "=" not in a and key != "--json":
                    next(it, None)
                continue
            out.append(a)
        passthrough = out
    rates = [20_000, 50_000, 75_000, 100_000, 125_000, 150_000, 200_000, 250_000, 300_000]
    if args.quick:
        args.step, args.latency_s, args.flood = 0.25, 1.5, 30_000
        rates = [20_000, 50_000, 100_000, 150_000]

    targets = []
    if uvloop_available():
        targets.append(MocapstreamTarget(True))
        targets.append(MocapstreamTarget(True, sources=["127.0.0.1"]))
    if not args.no_asyncio or not uvloop_available():
        targets.append(MocapstreamTarget(False))
    targets.append(BlockingTarget("view"))
    targets.append(BlockingTarget("codec"))
    if uvloop_available():
        targets.append(UvloopProtocolTarget())

    if args.only:
        targets = [t for t in targets if args.only in t.name] or targets[:1]
    slots = int(RATE_960 * args.latency_s + 10) * AVATARS_960
    runs: list[dict] = []
    old_runs: list[dict] = []
    t0 = time.perf_counter()
    load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    for rep in range(max(1, args.repeat)):
        if args.compare_commit:
            got = compare_commit(args.compare_commit, passthrough)
            if got:
                old_runs.extend(got)
            print(f"... {args.compare_commit} run {rep + 1} done "
                  f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
        sender = Sender(slots)
        results: dict[str, dict] = {}
        try:
            for target in targets:
                res = {
                    "ramp": ramp(target, sender, [] if args.skip_ramp else rates, args.step,
                                 args.tries),
                    "flood": flood(target, sender, args.flood),
                    "960fps": at_960(target, sender, args.latency_s),
                }
                results[target.name] = res
                print(f"... {target.name} done ({time.perf_counter() - t0:.0f} s)",
                      file=sys.stderr)
        finally:
            sender.close()
        runs.append(results)
    load1 = os.getloadavg()[0] if hasattr(os, "getloadavg") else None

    print(f"bench_receiver: Calc PNS packets of {len(_template())} bytes over loopback UDP; "
          f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs; {len(runs)} run(s) took "
          f"{time.perf_counter() - t0:.0f} s; load average {load0} at the start, {load1} at "
          "the end")
    summary = summarise(runs)
    print_summary(summary, "figures, min / median over the runs:")
    print(f"(lossless fps: highest paced rate with zero loss, {args.step:g} s per step, a step "
          f"passes if one of {args.tries} tries loses nothing; CPU us/frame: receiving process "
          f"CPU time per frame delivered at {rates[0]:,} fps; p50 / p99 / CPU %: at 960 frames/s, "
          f"4 performers at 240 Hz, sender stamp to delivery)")
    ours = targets[0].name
    if BARE in summary and ours in summary:
        me, bare = summary[ours], summary[BARE]
        parts = []
        for key, label, _, _ in FIGURES:
            a, b = me[key][1], bare[key][1]
            if a is not None and b:
                parts.append(f"{label} {a / b:.2f}x")
        print(f"ratios {ours} / {BARE} (medians, same run): " + ", ".join(parts))
        print("goals (same-run ratios against the bare loop):")
        for what, value, target, met in goals(summary, ours):
            shown = "-" if value is None else f"{value:.3g}"
            print(f"  {what}: {shown} (goal {target}): {'met' if met else 'NOT met'}")
    if old_runs:
        old = summarise(old_runs)
        print_summary(old, f"commit {args.compare_commit}, the same options, alternating with "
                      "this run, min / median:")
        print(f"change against {args.compare_commit} (medians; + is better, a fall of more "
              "than 10 % is marked):")
        for name in summary:
            if name not in old:
                continue
            parts = []
            for key, label, _, sign in FIGURES:
                a, b = summary[name][key][1], old[name][key][1]
                if a is None or not b:
                    continue
                change = sign * (a - b) / b
                parts.append(f"{label} {100 * change:+.0f}%{' FALLS' if change < -0.10 else ''}")
            print(f"  {name}: " + ", ".join(parts))
    if args.json:
        print(json.dumps({"runs": runs, "old_runs": old_runs}, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())

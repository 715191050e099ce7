#!/usr/bin/env python3
"""Replay server benchmark: send-time jitter against the schedule, drift, and the highest
sustained send rate, each next to a baseline measured in the same run.

- Baseline pacing: the naive loop ``send(); time.sleep(1 / fps)``, measured against the same
  absolute schedule (its lateness grows every frame: drift).
- ReplayServer at 240 Hz (1 performer), at 960 frames/s (4 performers at 240 Hz), and at 240 Hz
  from a CSV file (the streaming reader working in the same process).
- Highest sustained rate: ReplayServer with ``max_speed`` (encode + faults + send per frame),
  against a bare loop that only sends pre-encoded packets; and the pure core alone
  (``ReplayTicks``: read, number, encode, fault; no socket, no clock).

Packets go over loopback UDP to a socket nobody reads (the kernel drops what overflows), so the
figures are the sender's own. The machine is shared and noisy: compare within one run.
Default run about 45 s; ``--seconds`` sets each paced run's length.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from mocapstream.codecs import calc
from mocapstream.replay import ReplayServer, sources
from mocapstream.replay.pacing import JitterStats, Schedule, wait_until
from mocapstream.replay.ticks import MAX_SPEED_CHUNK, replay_ticks
from mocapstream.synth import generate


def sink() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


class RecordingJitter(JitterStats):
    """The server's jitter stats, also keeping every value (exact percentiles, drift)."""

    def __init__(self) -> None:
        super().__init__()
        self.values: list[int] = []

    def add(self, late_ns: int) -> None:
        self.values.append(late_ns)
        super().add(late_ns)


def stats(late_ns: list[int] | np.ndarray) -> dict:
    """Exact lateness figures; drift = median of the last tenth minus median of the first."""
    a = np.asarray(late_ns, dtype=np.float64) / 1000.0
    tenth = max(1, len(a) // 10)
    return {
        "count": len(a),
        "p50_us": round(float(np.percentile(a, 50)), 1),
        "p99_us": round(float(np.percentile(a, 99)), 1),
        "max_us": round(float(a.max()), 1),
        "drift_us": round(float(np.median(a[-tenth:]) - np.median(a[:tenth])), 1),
    }


def naive(fps: float, seconds: float, packets_per_tick: int, target) -> dict:
    """``send(); sleep(1/fps)``: lateness against t0 + i/fps."""
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    pkt = calc.encode(generate(1)[0])
    n = int(fps * seconds)
    late = np.empty(n, np.int64)
    t0 = time.perf_counter_ns()
    period = 1e9 / fps
    for i in range(n):
        now = time.perf_counter_ns()
        late[i] = now - (t0 + round(i * period))
        for _ in range(packets_per_tick):
            tx.sendto(pkt, target)
        time.sleep(1 / fps)
    tx.close()
    out = stats(late)
    sent_at = late + (np.arange(n) * period).round().astype(np.int64)
    interval_err = np.abs(np.diff(sent_at) - period) / 1000.0
    out["interval_error_p99_us"] = round(float(np.percentile(interval_err, 99)), 1)
    return out


def floor(fps: float, seconds: float, target) -> dict:
    """The machine's floor: the same absolute schedule and wait, one pre-encoded send, no
    server (no producer thread, no encoding): what any sender could do here right now."""
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    pkt = calc.encode(generate(1)[0])
    sched = Schedule(fps)
    n = int(fps * seconds)
    late = np.empty(n, np.int64)
    for i in range(n):
        due = sched.deadline_ns(i)
        late[i] = wait_until(due) - due
        tx.sendto(pkt, target)
    tx.close()
    return stats(late)


async def server(captures, fps: float, seconds: float, *, max_speed: bool = False,
                 target) -> dict:
    srv = ReplayServer(captures, udp=target, fps=fps, loop=True, duration=seconds,
                       max_speed=max_speed)
    srv._jitter = rec = RecordingJitter()  # bench-only: keep every value
    async with srv:
        s = await srv.wait_done()
    out = stats(rec.values) if rec.values else {}
    out["frames"] = s["frames"]
    out["frames_per_s"] = round(s["frames"] / s["duration_s"], 1) if s["duration_s"] else None
    return out


def core_rate(frames: np.ndarray, seconds: float) -> float:
    """Ticks per second of the pure core (a looping replay of ``frames``, nothing sent)."""
    core = replay_ticks(frames, rate_hz=240.0, loop=True, chunk=MAX_SPEED_CHUNK)
    end = time.perf_counter() + seconds
    t0 = time.perf_counter()
    n = 0
    for _ in core:
        n += 1
        if not n % 256 and time.perf_counter() >= end:
            break
    return n / (time.perf_counter() - t0)


def bare_send(seconds: float, target) -> float:
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    pkt = calc.encode(generate(1)[0])
    n = 0
    end = time.perf_counter() + seconds
    t0 = time.perf_counter()
    while time.perf_counter() < end:
        for _ in range(100):
            tx.sendto(pkt, target)
        n += 100
    tx.close()
    return n / (time.perf_counter() - t0)


async def first_packet_s(path: Path) -> float:
    """Seconds from opening the server to the first datagram arriving."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    loop = asyncio.get_running_loop()
    t0 = time.perf_counter()
    async with ReplayServer(path, udp=rx.getsockname(), fps=240):
        await loop.sock_recv(rx, 65536)
        elapsed = time.perf_counter() - t0
    rx.close()
    return elapsed


def big_csv(rows: int) -> Path:
    import tempfile

    from mocapstream.capture.csv import write_csv

    path = Path(tempfile.mkdtemp(prefix="bench_replay_")) / "big.csv"
    block = generate(2000, 240.0)
    parts = []
    for k in range(rows // 2000):
        part = block.copy()
        part["frame"] += k * 2000
        parts.append(part)
    write_csv(path, parts)
    return path


def row(name: str, d: dict) -> str:
    return (f"{name:<44} p50 {d['p50_us']:>9} us  p99 {d['p99_us']:>9} us  "
            f"max {d['max_us']:>9} us  drift {d['drift_us']:>9} us")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=6.0, help="length of each paced run")
    ap.add_argument("--max-seconds", type=float, default=3.0, help="length of max-speed runs")
    ap.add_argument("--big-rows", type=int, default=10_000,
                    help="rows of the large CSV for the time-to-first-packet figure")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rx = sink()
    target = rx.getsockname()
    res: dict = {}
    one = generate(240 * 2, 240.0, seed=1)
    four = [generate(240 * 2, 240.0, seed=k, avatar=k) for k in range(4)]
    csv = Path(__file__).resolve().parents[1] / "fixtures" / "walk-240hz-lost.csv.gz"

    res["naive_240"] = naive(240, args.seconds, 1, target)
    res["floor_240"] = floor(240, args.seconds, target)
    res["server_240"] = asyncio.run(server(one, 240, args.seconds, target=target))
    res["naive_960"] = naive(240, args.seconds, 4, target)
    res["server_960_4x240"] = asyncio.run(server(four, 240, args.seconds, target=target))
    if csv.is_file():
        res["server_240_csv"] = asyncio.run(server(csv, 240, args.seconds, target=target))
        sources.CHILD_READER = False
        res["server_240_csv_thread"] = asyncio.run(server(csv, 240, args.seconds,
                                                          target=target))
        sources.CHILD_READER = True
    res["bare_send_per_s"] = round(bare_send(args.max_seconds, target))
    res["server_max"] = asyncio.run(server(one, 240, args.max_seconds, max_speed=True,
                                           target=target))
    res["core_per_s"] = round(core_rate(one, args.max_seconds))
    big = big_csv(args.big_rows)
    res["first_packet_s"] = {
        "fixture": round(asyncio.run(first_packet_s(csv)), 3) if csv.is_file() else None,
        "big_csv": round(asyncio.run(first_packet_s(big)), 3),
        "big_csv_mb": round(big.stat().st_size / 1e6, 1),
    }
    big.unlink()
    big.parent.rmdir()
    rx.close()
    if args.json:
        print(json.dumps(res))
        return 0
    print("send-time lateness against the absolute schedule t0 + i/fps (same run, same machine;"
          " drift = median lateness of the last tenth of the run minus the first tenth):")
    print(row("baseline: send; sleep(1/240)      240 Hz", res["naive_240"]))
    print(row("floor: absolute wait + send only   240 Hz", res["floor_240"]))
    print(row("ReplayServer, 1 performer         240 Hz", res["server_240"]))
    print(row("baseline: 4 sends; sleep(1/240)   960/s", res["naive_960"]))
    print(row("ReplayServer, 4 performers x 240  960/s", res["server_960_4x240"]))
    if "server_240_csv" in res:
        print(row("ReplayServer, CSV, reader process 240 Hz", res["server_240_csv"]))
        print(row("ReplayServer, CSV, reader thread  240 Hz", res["server_240_csv_thread"]))
    b, m = res["bare_send_per_s"], res["server_max"]["frames_per_s"]
    print(f"highest sustained send rate: ReplayServer --max {m:,.0f} frames/s (calc, encode + "
          f"send); bare sendto loop of one pre-encoded packet {b:,.0f}/s; ratio {m / b:.2f}")
    print(f"the pure core alone (read, number, encode, fault; nothing sent): "
          f"{res['core_per_s']:,.0f} ticks/s")
    n, s = res["naive_240"], res["server_240"]
    print(f"at 240 Hz: p99 server/baseline {s['p99_us'] / max(n['p99_us'], 1):.4f}; drift over "
          f"{args.seconds:g} s: server {s['drift_us']} us, baseline {n['drift_us']} us "
          f"(the baseline's frame-to-frame interval error p99 {n['interval_error_p99_us']} us)")
    fp = res["first_packet_s"]
    print(f"time to the first packet: {fp['fixture']} s for the bundled 1.9 MB fixture, "
          f"{fp['big_csv']} s for a {fp['big_csv_mb']} MB CSV (open, first batch, queue prefill)")
    f = res["floor_240"]
    print(f"at 240 Hz: p99 server/floor {s['p99_us'] / max(f['p99_us'], 1):.2f} (the floor is "
          "this machine's scheduling noise at this moment)")
    print(f"goal p99 < 1000 us at 240 Hz: {'met' if s['p99_us'] < 1000 else 'NOT met'} in this run "
          f"({s['p99_us']} us); no long-run drift: server drift {s['drift_us']} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

#!/usr/bin/env python
"""Benchmark ``mocapstream foxglove`` (the live path to Foxglove) against the same receiver
without the Foxglove server, both measured in the same run.

A sender process (multiprocessing, spawn) replays ``--performers`` synthetic performers
(``mocapstream.synth``, one capture each, so each goes out as its own avatar) at ``--rate`` Hz
over loopback UDP for ``--seconds`` s, with ``ReplayServer`` (real Calc packets, one datagram per
performer and frame). The receiving side is a real ``mocapstream`` process:

- baseline: ``mocapstream listen --json`` (the receiver, its ring and a per-batch callback);
- foxglove: ``mocapstream foxglove --json --avatars N`` (the same receiver and a ring
  subscription; the scene encoder and the SDK's WebSocket server in its server process, whose CPU
  is shown on its own line), with one viewer connected
  and subscribed to every channel: this process's Foxglove WebSocket client
  (tests/foxglove_ws.py), which counts the messages it receives;
- foxglove, no viewer: the same command with nobody connected (nothing is encoded).

Figures per run: frames sent, received (and per second), the receiver's loss (gaps, kernel
drops, malformed, subscription drops) while the viewer is connected, frames published and the
viewer's messages received, and the receiving process's CPU (user + system, every thread, from
/proc) from the replay's start to its end, start-up excluded: microseconds per frame and
percent of one core, and the ratio to the baseline.
The machine's load average is printed before and after: the machine is shared, so compare the
rows of one run (``--repeat`` alternates the two).

Run: ``python tools/bench_foxglove.py`` (about 1 min); ``--seconds 3 --repeat 1`` for a smoke run.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT))

ENV = {**os.environ, "PYTHONUNBUFFERED": "1",
       "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")])}


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sender_main(port: int, performers: int, rate: float, seconds: float, go, out) -> None:
    """The sender process: make the captures, wait for ``go``, replay them, report the count."""
    from mocapstream import ReplayServer
    from mocapstream.synth import generate

    n = int(rate * seconds)
    captures = [generate(n, rate, seed=100 + k) for k in range(performers)]
    out.put("ready")
    go.wait()

    async def play() -> dict:
        async with ReplayServer(captures, udp=("127.0.0.1", port), fps=rate) as rs:
            return await rs.wait_done()

    summary = asyncio.run(play())
    out.put({"frames_sent": int(summary.get("frames_sent", 0)),
             "duration_s": summary.get("duration_s")})


class Child:
    """A ``mocapstream`` process whose stderr lines are collected."""

    def __init__(self, *argv: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "mocapstream", *argv],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env=ENV)
        self.lines: list[str] = []
        self.cond = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            with self.cond:
                self.lines.append(line.rstrip("\n"))
                self.cond.notify_all()

    def wait_line(self, pattern: str, timeout: float = 60.0) -> re.Match:
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                for line in self.lines:
                    m = re.search(pattern, line)
                    if m:
                        return m
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    raise RuntimeError(f"no line {pattern!r}: {self.lines}")
                self.cond.wait(min(left, 0.5))

    def wait_count(self, pattern: str, n: int, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        with self.cond:
            while sum(1 for line in self.lines if re.search(pattern, line)) < n:
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    raise RuntimeError(f"not {n} lines {pattern!r}: {self.lines}")
                self.cond.wait(min(left, 0.5))

    def stop(self) -> tuple[dict, float]:
        """SIGINT; the last JSON line of stdout and the CPU seconds the whole process used."""
        self.proc.send_signal(signal.SIGINT)
        out = self.proc.stdout.read()
        _, status, usage = os.wait4(self.proc.pid, 0)
        self.proc.returncode = os.waitstatus_to_exitcode(status)
        lines = [s for s in out.splitlines() if s.startswith("{")]
        summary = json.loads(lines[-1]) if lines else {}
        return summary, usage.ru_utime + usage.ru_stime


def own_cpu_s(pid: int) -> float:
    """A process's CPU time so far (user + system, every thread), from /proc (Linux)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except FileNotFoundError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except FileNotFoundError:
        return []


def cpu_s(pid: int) -> tuple[float, float]:
    """(the process's CPU s, its child processes' CPU s): ``foxglove`` serves from a child."""
    return own_cpu_s(pid), sum(own_cpu_s(c) for c in children(pid))


def start_sender(port: int, args: argparse.Namespace):
    ctx = mp.get_context("spawn")
    go, out = ctx.Event(), ctx.Queue()
    p = ctx.Process(target=sender_main,
                    args=(port, args.performers, args.rate, args.seconds, go, out))
    p.start()
    assert out.get(timeout=120) == "ready"
    return p, go, out


def loss(summary: dict) -> dict:
    udp = summary.get("receiver", {}).get("udp", {})
    return {"gaps": summary.get("gaps", 0), "kernel_drops": udp.get("kernel_drops", 0),
            "malformed": summary.get("malformed_total", 0),
            "subscriber_dropped": summary.get("subscriber_dropped", 0)}


def run_baseline(args: argparse.Namespace) -> dict:
    port = free_udp_port()
    sender, go, out = start_sender(port, args)
    child = Child("listen", "--udp", f"127.0.0.1:{port}", "--json", "--interval", "5")
    from tests.cli_helpers import wait_udp_bound

    wait_udp_bound(port, child.proc, timeout=60.0)
    c0, t0 = cpu_s(child.proc.pid), time.monotonic()
    go.set()
    sent = out.get(timeout=args.seconds + 120)
    sender.join()
    c1, wall = cpu_s(child.proc.pid), time.monotonic() - t0
    summary, _ = child.stop()
    return {"mode": "baseline (listen)", "sent": sent["frames_sent"],
            "send_s": sent["duration_s"],
            "received": summary.get("frames", 0), "wall_s": wall, "cpu_s": c1[0] - c0[0],
            "server_cpu_s": c1[1] - c0[1], "loss": loss(summary)}


def run_foxglove_alone(args: argparse.Namespace) -> dict:
    """The server with no viewer: nothing is subscribed, so nothing is encoded."""
    return run_foxglove(args, viewer=False)


def run_foxglove(args: argparse.Namespace, viewer: bool = True) -> dict:
    from tests.foxglove_ws import FoxgloveClient

    port = free_udp_port()
    sender, go, out = start_sender(port, args)
    child = Child("foxglove", "--udp", f"127.0.0.1:{port}", "--port", "0", "--json",
                  "--avatars", str(args.performers))
    ws_port = int(child.wait_line(r"foxglove: port (\d+)$").group(1))
    topics = 2 * args.performers

    async def view() -> tuple[dict, dict, float, float]:
        client = None
        if viewer:
            client = await FoxgloveClient.connect(f"ws://127.0.0.1:{ws_port}",
                                                  auto_subscribe=True, keep=False)
            await client.wait_until(lambda: len(client.subscriptions) >= topics, 60)
            # the server took every subscription: the replay starts only then
            await asyncio.to_thread(child.wait_count, r"viewer \d+ subscribed to ", topics)
        c0, t0 = cpu_s(child.proc.pid), time.monotonic()
        go.set()
        sent = await asyncio.to_thread(out.get, True, args.seconds + 120)
        await asyncio.to_thread(sender.join)
        c1, wall = cpu_s(child.proc.pid), time.monotonic() - t0  # the sending window
        cpu = (c1[0] - c0[0], c1[1] - c0[1])
        want = 2 * sent["frames_sent"]
        if client is not None:
            try:  # what is still on its way to the viewer; one that lost some stops short
                await client.wait_until(lambda: sum(client.counts.values()) >= want, 10)
            except TimeoutError:
                pass
        summary, _ = await asyncio.to_thread(child.stop)
        counts = {} if client is None else dict(client.counts)
        if client is not None:
            await client.close()
        return sent, {"summary": summary, "counts": counts}, wall, cpu

    sent, got, wall, cpu = asyncio.run(view())
    s = got["summary"]
    return {"mode": "foxglove + 1 viewer" if viewer else "foxglove, no viewer",
            "sent": sent["frames_sent"],
            "send_s": sent["duration_s"],
            "received": s.get("frames", 0), "published": s.get("frames_published", 0),
            "viewer_messages": sum(got["counts"].values()), "wall_s": wall, "cpu_s": cpu[0],
            "server_cpu_s": cpu[1],
            "encode_cpu_s": s.get("encode_cpu_s"), "loss": loss(s)}


def show(r: dict) -> str:
    per_frame = 1e6 * r["cpu_s"] / max(r["received"], 1)
    rate = r["received"] / (r["send_s"] or r["wall_s"])
    text = (f"{r['mode']:<22} sent {r['sent']:>6}  received {r['received']:>6} "
            f"({rate:7.1f}/s)  CPU {per_frame:6.1f} us/frame, "
            f"{100 * r['cpu_s'] / r['wall_s']:5.1f} % of a core  loss {r['loss']}")
    if "published" in r:
        server = 1e6 * r["server_cpu_s"] / max(r["received"], 1)
        text += (f"\n{'':<22} server process CPU {server:6.1f} us/frame, "
                 f"{100 * r['server_cpu_s'] / r['wall_s']:5.1f} % of a core"
                 f"\n{'':<22} published {r['published']} "
                 f"({r['published'] / (r['send_s'] or r['wall_s']):.1f}/s)"
                 f", viewer got {r['viewer_messages']} messages (want {2 * r['sent']}), "
                 f"encode+log {r['encode_cpu_s']} s CPU")
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--performers", type=int, default=10)
    ap.add_argument("--rate", type=float, default=240.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--json", action="store_true", help="the runs as one JSON line at the end")
    args = ap.parse_args()
    print(f"{args.performers} performers x {args.rate:g} Hz for {args.seconds:g} s, "
          f"{os.cpu_count()} CPUs; load average before {os.getloadavg()}", flush=True)
    runs = []
    for _ in range(args.repeat):
        for fn in (run_baseline, run_foxglove, run_foxglove_alone):
            r = fn(args)
            runs.append(r)
            print(show(r), f"(load {os.getloadavg()[0]:.2f})", flush=True)
    print(f"load average after {os.getloadavg()}")
    base = [r for r in runs if r["mode"].startswith("baseline")]
    fox = [r for r in runs if r["mode"] == "foxglove + 1 viewer"]
    alone = [r for r in runs if r["mode"] == "foxglove, no viewer"]

    def per_frame(rs: list[dict], key: str = "cpu_s") -> float:
        return sorted(1e6 * r[key] / max(r["received"], 1) for r in rs)[len(rs) // 2]

    b, f, a = per_frame(base), per_frame(fox), per_frame(alone)
    fs, as_ = per_frame(fox, "server_cpu_s"), per_frame(alone, "server_cpu_s")
    print(f"median receiving-process CPU per frame: baseline {b:.1f} us; foxglove with a viewer "
          f"{f:.1f} us ({f / b:.2f}x the baseline); foxglove without a viewer {a:.1f} us "
          f"({a / b:.2f}x)")
    print(f"median server-process CPU per frame: with a viewer {fs:.1f} us, without {as_:.1f} us;"
          f" receiver + server with a viewer {(f + fs) / b:.2f}x the baseline")
    if args.json:
        print(json.dumps(runs))


if __name__ == "__main__":
    main()

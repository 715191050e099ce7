"""LSL outlet throughput: 10 performers x 240 Hz through ``mocapstream lsl`` to a pylsl inlet in
another process, with ``mocapstream listen`` on the same stream as the baseline.

Four processes: a paced UDP sender of pre-encoded Calc packets (10 avatars, 240 Hz each) that
sends every datagram twice, to ``mocapstream lsl`` and to ``mocapstream listen`` (the same
stream to both); an inlet process that resolves the 10 outlets by source_id, pulls every
sample and checks the frame numbers (gaps, order) and time stamps (monotonic; receipt minus
stamp, the time a sample took from our receive stamp through the outlet to the inlet, over the
samples received from a second after the inlet connected).

Printed: frames sent, received by each command (gaps), pushed, taken by the inlet (lost =
sent - taken), the CPU share of ``mocapstream lsl`` next to ``mocapstream listen`` over the
same seconds, and the machine's load average.

Usage: ``python tools/bench_lsl.py [--seconds 20] [--performers 10] [--rate 240]``
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

MOCAP = [sys.executable, "-m", "mocapstream"]


def sender_main(ports: list[int], performers: int, rate: float, seconds: float) -> None:
    """Each tick one Calc packet per performer, to every port."""
    import struct

    from mocapstream.codecs import calc
    from mocapstream.synth import generate

    marker = 0x0A0B0C0D
    probe = generate(1, 240.0, start_frame=marker)
    offset = calc.encode(probe[0]).find(struct.pack("<I", marker))
    templates = []
    for k in range(performers):
        frames = generate(240, 240.0, seed=4 + k)
        frames["avatar"] = k
        templates.append([bytearray(calc.encode(f)) for f in frames])
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 8 << 20)
    addrs = [("127.0.0.1", p) for p in ports]
    ticks = int(seconds * rate)
    print("ready", flush=True)
    sys.stdin.readline()  # go
    t0 = time.perf_counter()
    for i in range(ticks):
        for k in range(performers):
            pkt = templates[k][i % 240]
            struct.pack_into("<I", pkt, offset, i)
            for addr in addrs:
                sock.sendto(pkt, addr)
        ahead = (i + 1) / rate - (time.perf_counter() - t0)
        if ahead > 0.0005:
            time.sleep(ahead)
    dt = time.perf_counter() - t0
    print(json.dumps({"frames_sent": ticks * performers, "ticks": ticks, "seconds": dt}),
          flush=True)


def inlet_main(sids: list[str], expect: int, idle: float) -> None:
    """Pull every sample of the outlets; count, check numbers and stamps."""
    from mocapstream.lsl._pylsl import load
    from mocapstream.lsl.channels import Layout

    pylsl = load("bench")
    layout = Layout.select()
    inlets = []
    for sid in sids:
        found = pylsl.resolve_byprop("source_id", sid, minimum=1, timeout=60)
        if not found:
            print(json.dumps({"error": f"no outlet {sid}"}), flush=True)
            return
        inlet = pylsl.StreamInlet(found[0], max_buflen=60)
        inlet.open_stream(timeout=30)
        inlets.append(inlet)
    print("ready", flush=True)
    # frames held until this inlet connected (--wait-consumer) come late by design: the delay
    # figures are of the samples received a second after connecting
    steady = pylsl.local_clock() + 1.0
    buf = np.empty((4096, len(layout)), np.float32)
    taken = [0] * len(inlets)
    last = [-1] * len(inlets)
    gaps = disorder = nonmono = 0
    prev_ts = [0.0] * len(inlets)
    delays: list[np.ndarray] = []
    t_last = time.monotonic()
    while sum(taken) < expect and time.monotonic() - t_last < idle:
        got_any = False
        for k, inlet in enumerate(inlets):
            _, ts = inlet.pull_chunk(timeout=0.0, max_samples=len(buf), dest_obj=buf)
            n = len(ts)
            if not n:
                continue
            now = pylsl.local_clock()
            got_any = True
            ts = np.asarray(ts)
            numbers = layout.to_frames(buf[:n])["frame"]
            steps = np.diff(np.concatenate(([last[k]], numbers))) if last[k] >= 0 else np.diff(
                numbers)
            gaps += int(np.clip(steps - 1, 0, None).sum())
            disorder += int((steps <= 0).sum())
            nonmono += int((np.diff(np.concatenate(([prev_ts[k]], ts))) < 0).sum())
            prev_ts[k] = float(ts[-1])
            last[k] = int(numbers[-1])
            delays.append((now - ts)[ts > steady])
            taken[k] += n
        if got_any:
            t_last = time.monotonic()
        else:
            time.sleep(0.002)  # polling ten inlets without a select()
    d = np.concatenate(delays) * 1e3 if delays else np.zeros(1)
    print(json.dumps({"taken": sum(taken), "per_outlet": taken, "gaps": gaps,
                      "out_of_order": disorder, "stamps_not_monotonic": nonmono,
                      "delay_ms": {"p50": round(float(np.percentile(d, 50)), 3),
                                   "p99": round(float(np.percentile(d, 99)), 3),
                                   "max": round(float(d.max()), 3)}}), flush=True)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a running process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def wait_bound(port: int, proc: subprocess.Popen, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"exited early: {proc.communicate()}")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                return
        time.sleep(0.02)
    raise RuntimeError("never bound its port")


def last_json(text: str) -> dict:
    for line in reversed(text.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    return {}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--performers", type=int, default=10)
    ap.add_argument("--rate", type=float, default=240.0)
    ap.add_argument("--_sender", nargs=4, help=argparse.SUPPRESS)
    ap.add_argument("--_inlet", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._sender:
        ports, performers, rate, seconds = args._sender
        sender_main([int(p) for p in ports.split(",")], int(performers), float(rate),
                    float(seconds))
        return 0
    if args._inlet:
        sids, expect, idle = args._inlet
        inlet_main(json.loads(sids), int(expect), float(idle))
        return 0

    from mocapstream.lsl.channels import Layout
    from mocapstream.lsl.outlet import source_id

    p_lsl, p_listen = free_port(), free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True, "env": env}
    lsl = subprocess.Popen([*MOCAP, "lsl", "--udp", f"127.0.0.1:{p_lsl}", "--rate",
                            str(args.rate), "--wait-consumer", "60", "--quiet", "--json"], **pipes)
    listen = subprocess.Popen([*MOCAP, "listen", "--udp", f"127.0.0.1:{p_listen}", "--json",
                               "--interval", "5"], **pipes)
    wait_bound(p_lsl, lsl)
    wait_bound(p_listen, listen)
    me = [sys.executable, __file__]
    sender = subprocess.Popen([*me, "--_sender", f"{p_lsl},{p_listen}", str(args.performers),
                               str(args.rate), str(args.seconds)],
                              stdin=subprocess.PIPE, **pipes)
    assert sender.stdout.readline().strip() == "ready"
    layout = Layout.select()
    sids = [source_id(f"udp://127.0.0.1:{p_lsl}", "calc", k, layout)
            for k in range(args.performers)]
    expect = int(args.seconds * args.rate) * args.performers
    inlet = subprocess.Popen([*me, "--_inlet", json.dumps(sids), str(expect), "10"], **pipes)
    load0 = os.getloadavg()
    c0 = {"lsl": cpu_seconds(lsl.pid), "listen": cpu_seconds(listen.pid)}
    t0 = time.monotonic()
    sender.stdin.write("go\n")
    sender.stdin.flush()
    # the outlets appear with the first frames, the inlet connects, held frames go out
    ready = inlet.stdout.readline().strip()
    if ready != "ready":
        print("inlet:", ready, inlet.stderr.read()[-2000:])
    sent = json.loads(sender.stdout.readline())
    c1 = {"lsl": cpu_seconds(lsl.pid), "listen": cpu_seconds(listen.pid)}
    t1 = time.monotonic()
    load1 = os.getloadavg()
    taken_out, _ = inlet.communicate(timeout=120)
    taken = last_json(taken_out)
    for proc in (lsl, listen):
        proc.send_signal(signal.SIGINT)
    lsl_out, lsl_err = lsl.communicate(timeout=60)
    listen_out, listen_err = listen.communicate(timeout=60)
    sender.wait(timeout=30)
    s_lsl, s_listen = last_json(lsl_out), last_json(listen_out)
    wall = t1 - t0
    share = {k: (c1[k] - c0[k]) / wall for k in c0}
    result = {
        "performers": args.performers,
        "rate_hz": args.rate,
        "seconds": round(sent["seconds"], 2),
        "frames_sent": sent["frames_sent"],
        "send_rate_frames_s": round(sent["frames_sent"] / sent["seconds"], 1),
        "lsl": {"received": s_lsl.get("frames"), "gaps": s_lsl.get("gaps"),
                "pushed": s_lsl.get("pushed"), "dropped_by_outlet": s_lsl.get("dropped_by_outlet"),
                "kernel_drops": s_lsl.get("kernel_drops", 0),
                "cpu_share": round(share["lsl"], 3)},
        "listen": {"received": s_listen.get("frames"), "gaps": s_listen.get("gaps"),
                   "cpu_share": round(share["listen"], 3)},
        # the same stream, the same run: what the outlet costs over receiving alone
        "cpu_ratio_lsl_to_listen": round(share["lsl"] / share["listen"], 2)
        if share["listen"] > 0 else None,
        "inlet": taken,
        "lost_outlet_to_inlet": None if not taken else (s_lsl.get("pushed") or 0) - taken.get(
            "taken", 0),
        "lost_end_to_end": None if not taken else sent["frames_sent"] - taken.get("taken", 0),
        "loadavg_1m": [round(load0[0], 2), round(load1[0], 2)],
        "cpus": os.cpu_count(),
    }
    print(json.dumps(result, indent=1))
    if lsl.returncode or listen.returncode:
        print("lsl stderr:", lsl_err[-2000:], "listen stderr:", listen_err[-2000:])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Fan-out and recording throughput, each next to a baseline measured in the same run.

1. ZeroMQ end to end, three processes: a paced UDP sender of Calc packets (pre-encoded; the
   replay server itself paces about 25k frames/s here) ->
   ``mocapstream publish`` (receiver + publisher) -> a subscriber process counting frames,
   gaps (frame numbers) and ZeroMQ drops (publisher sequence). Paced at increasing rates; the
   figure is the highest rate delivered with zero gaps. Baseline: raw pyzmq PUB -> SUB of the
   same 4.8 KB bytes between two processes (no receiver, no envelope). Each rate runs twice,
   plain and with CURVE (``publish --curve-secret --curve-allow``, a subscriber with a listed
   key), alternately, and the CURVE run is printed beside the plain one with the ratios.
2. Recording, frames/s and bytes per frame, each compression (none, zstd, lz4): the ``mcap``
   package's own writer (unchunked; and chunked with CRCs, a chunk per 240-frame flush) storing
   the same bytes per frame (baselines, no logic of ours); the unchunked numpy writer mocapstream
   used before chunked recordings (no CRCs); ``McapWriter`` (chunked, CRC-checked, a chunk per
   flush); and the whole recorder (queue, writer thread, flushes) writing MCAP and CSV. Goal:
   10 performers x 240 Hz = 2400 /s with at least 5x headroom.
3. Live: ``mocapstream replay`` of 10 performers at 240 Hz -> Receiver -> recorder, to CSV,
   CSV.gz and MCAP (each compression): every frame written, none skipped, in real time.

Usage: ``python tools/bench_fanout.py [--rates 20000,50000,80000] [--seconds 3] [--quick]``
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import select
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

MOCAP = [sys.executable, "-m", "mocapstream"]


# ---- subscriber process ------------------------------------------------------------------------


def subscriber_main(url: str, expect: int, idle: float, curve: list[str]) -> None:
    """Count frames of the measured run (after a 'warm-up' frame from another range)."""
    from mocapstream.zmq import subscribe_blocking

    keys = {"curve_secret": curve[0], "curve_server_key": curve[1]} if curve else {}
    sub = subscribe_blocking(url, **keys)
    print("ready", flush=True)
    n = 0
    t_first = t_last = None
    first_frame = None
    while n < expect:
        try:
            b = sub.read(8192, timeout=idle if n else 60)
        except TimeoutError:
            break
        now = time.perf_counter()
        if int(b["frame"][0]) >= 10_000_000:  # warm-up frames: announce, don't count
            print("warm", flush=True)
            continue
        if t_first is None:
            t_first = now
            first_frame = int(b["frame"][0])
            base = sub.stats()
        n += len(b)
        t_last = now
    s = sub.stats()
    out = {
        "frames": n,
        "first_frame": first_frame,
        "seconds": (t_last - t_first) if t_first else 0.0,
        "gaps": s["gaps"] - base["gaps"] if t_first else 0,
        "dropped": s["dropped"] - base["dropped"] if t_first else 0,
        "malformed": s["malformed"],
    }
    print(json.dumps(out), flush=True)


def raw_subscriber_main(url: str, expect: int) -> None:
    import zmq

    sock = zmq.Context.instance().socket(zmq.SUB)
    sock.setsockopt(zmq.RCVHWM, 100_000)
    sock.connect(url)
    sock.setsockopt(zmq.SUBSCRIBE, b"")
    print("ready", flush=True)
    n = 0
    t0 = None
    while n < expect:
        if not sock.poll(3000):
            break
        parts = sock.recv_multipart()
        if parts[0] == b"warm":
            print("warm", flush=True)
            continue
        if t0 is None:
            t0 = time.perf_counter()
        n += 1
    dt = time.perf_counter() - t0 if t0 else 0.0
    print(json.dumps({"frames": n, "seconds": dt}), flush=True)


def sender_main(port: int, rate: float, n: int) -> None:
    """Paced UDP sender of pre-encoded Calc frames (the replay server paces ~25k/s here)."""
    import struct

    from mocapstream.codecs import calc
    from mocapstream.synth import generate

    frames = generate(240, 240.0, seed=4)
    templates = [bytearray(calc.encode(f)) for f in frames]
    offset = calc.encode(generate(1, 240.0, start_frame=0x0A0B0C0D)[0]).find(
        struct.pack("<I", 0x0A0B0C0D)
    )
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
    addr = ("127.0.0.1", port)
    pack_into = struct.pack_into
    send = sock.sendto
    t0 = time.perf_counter()
    for i in range(n):
        pkt = templates[i % 240]
        pack_into("<I", pkt, offset, i)
        send(pkt, addr)
        if i & 15 == 15:
            ahead = (i + 1) / rate - (time.perf_counter() - t0)
            if ahead > 0.0005:
                time.sleep(ahead)
            elif ahead < -0.002:
                # descheduled: forgive the debt instead of bursting at full speed to catch up
                # (a burst of thousands of datagrams is not what a mocap source sends)
                t0 += -ahead - 0.002
    dt = time.perf_counter() - t0
    print(json.dumps({"frames_sent": n, "seconds": dt, "send_rate": n / dt}), flush=True)


# ---- helpers -----------------------------------------------------------------------------------


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_line(proc: subprocess.Popen, want: str, timeout: float = 60) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"process ended before {want!r}")
        if want in line:
            return line
    raise RuntimeError(f"timed out waiting for {want!r}")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a running process (Linux /proc), 0 when unavailable."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def capture_file(tmp: Path, n: int = 2400) -> Path:
    from mocapstream.capture.mcap import McapWriter
    from mocapstream.synth import generate

    path = tmp / "source.mcap"
    with McapWriter(path, overwrite=True) as w:
        w.write(generate(n, 240.0, seed=1))
    return path


# ---- 1. ZeroMQ end to end ----------------------------------------------------------------------


def make_keys(tmp: Path) -> dict[str, list[str]]:
    """A server pair and a client pair, the client's public key in an allow directory."""
    import shutil

    from mocapstream.zmq.keys import generate_keys

    server = generate_keys(tmp / "keys", "server", overwrite=True)
    client = generate_keys(tmp / "keys", "client", overwrite=True)
    allow = tmp / "keys" / "allow"
    allow.mkdir(exist_ok=True)
    shutil.copy(client[0], allow / "client.key")
    return {"publish": ["--curve-secret", str(server[1]), "--curve-allow", str(allow)],
            "subscriber": [str(client[1]), str(server[0])]}


def zmq_end_to_end(tmp: Path, capture: Path, rate: int, seconds: float,
                   keys: dict[str, list[str]] | None = None) -> dict:
    udp = free_port(socket.SOCK_DGRAM)
    url = f"tcp://127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    n = int(rate * seconds)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    pub = subprocess.Popen(
        [*MOCAP, "publish", "--udp", f"127.0.0.1:{udp}", "--bind", url, "--quiet",
         *(keys["publish"] if keys else [])],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    sub = subprocess.Popen(
        [sys.executable, __file__, "--_subscriber", url, str(n),
         *(keys["subscriber"] if keys else [])],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        line = pub.stderr.readline()
        if "->" not in line:
            raise RuntimeError(f"publisher did not start: {line}{pub.stderr.read()}")
        wait_line(sub, "ready")
        # warm-up: replay a few frames from another number range until the subscriber sees one
        # (PUB/SUB drops everything sent before the subscription reached the publisher)
        for _ in range(50):
            _warm(udp)
            ready, _, _ = select.select([sub.stdout], [], [], 0.3)
            if ready and "warm" in sub.stdout.readline():
                break
        else:
            raise RuntimeError("subscriber never joined")
        cpu_pub0, cpu_sub0 = cpu_seconds(pub.pid), cpu_seconds(sub.pid)
        t0 = time.perf_counter()
        rep = subprocess.run(
            [sys.executable, __file__, "--_sender", str(udp), str(rate), str(n)],
            capture_output=True,
            text=True,
            env=env,
        )
        send_s = time.perf_counter() - t0
        while True:
            line = sub.stdout.readline()
            if not line or line.startswith("{"):
                break
        result = json.loads(line) if line else {"frames": 0, "seconds": 0}
        result["cpu_publish_s"] = cpu_seconds(pub.pid) - cpu_pub0
        result["cpu_subscriber_s"] = cpu_seconds(sub.pid) - cpu_sub0
    finally:
        for p in (sub, pub):
            p.terminate()
        for p in (sub, pub):
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
    replay = {}
    if rep.returncode == 0 and rep.stdout.strip():
        replay = json.loads(rep.stdout.strip().splitlines()[-1])
    result["target_rate"] = rate
    result["expected"] = n
    result["sent"] = replay.get("frames_sent", 0)
    result["send_rate"] = replay.get("send_rate", 0.0)
    result["send_seconds"] = round(send_s, 2)
    result["rate"] = result["frames"] / result["seconds"] if result["seconds"] else 0.0
    result["missing"] = n - result["frames"]
    return result


def _warm(udp: int) -> None:
    """A few Calc frames numbered 10,000,000+ straight over UDP (the subscriber skips them)."""
    from mocapstream.codecs import calc
    from mocapstream.synth import generate

    f = generate(1, 240.0, start_frame=10_000_000)
    pkt = calc.encode(f[0])
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(pkt, ("127.0.0.1", udp))


def zmq_raw_baseline(count: int) -> dict:
    import zmq

    from mocapstream.record import FRAME_DTYPE

    sock = zmq.Context.instance().socket(zmq.PUB)
    sock.setsockopt(zmq.SNDHWM, 100_000)
    sock.bind("tcp://127.0.0.1:*")
    url = sock.getsockopt_string(zmq.LAST_ENDPOINT)
    sub = subprocess.Popen(
        [sys.executable, __file__, "--_raw_subscriber", url, str(count)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        wait_line(sub, "ready")
        while True:
            sock.send_multipart([b"warm", b""])
            ready, _, _ = select.select([sub.stdout], [], [], 0.05)
            if ready and "warm" in sub.stdout.readline():
                break
        payload = bytes(FRAME_DTYPE.itemsize)
        topic = b"avatar.0."
        for _ in range(count):
            sock.send_multipart([topic, payload])
        while True:
            line = sub.stdout.readline()
            if not line or line.startswith("{"):
                break
        out = json.loads(line)
    finally:
        sub.kill()
        sock.close(0)
    out["rate"] = out["frames"] / out["seconds"] if out["seconds"] else 0.0
    out["lost"] = count - out["frames"]
    return out


# ---- 2. recording ------------------------------------------------------------------------------


def mcap_baseline(frames: np.ndarray, path: Path, compression: str | None = None) -> float:
    """The mcap package's Writer, a message per frame: unchunked (``compression`` None), or
    chunked with CRCs and a ``flush()`` (closing the chunk) every 240 frames."""
    from mcap.writer import CompressionType, IndexType, Writer

    datas = [frames[i : i + 1].tobytes() for i in range(len(frames))]
    times = frames["recv_wall_ns"].tolist()
    t0 = time.perf_counter()
    with open(path, "wb") as fh:
        if compression is None:
            w = Writer(
                fh,
                use_chunking=False,
                compression=CompressionType.NONE,
                index_types=IndexType.METADATA,
            )
        else:
            w = Writer(
                fh,
                compression=CompressionType[compression.upper()],
                enable_crcs=True,
                enable_data_crcs=True,
            )
        w.start()
        s = w.register_schema("frame", "x", b"")
        c = w.register_channel("/avatar/0", "x", s)
        for i, d in enumerate(datas):
            w.add_message(c, times[i], d, times[i])
            if i % 240 == 239:
                if compression is None:
                    fh.flush()
                else:
                    w.flush()
        w.finish()
    return len(frames) / (time.perf_counter() - t0)


def mcap_unchunked_numpy(frames: np.ndarray, path: Path) -> float:
    """The writer mocapstream used before chunked recordings: every batch's Message records
    built at once with numpy and written in one call into an unchunked file (no CRCs). Only
    the cost of the records is kept here (its summary statistics are not)."""
    from mcap.opcode import Opcode
    from mcap.writer import CompressionType, IndexType, Writer

    from mocapstream.record import FRAME_DTYPE

    raw = np.dtype((np.void, FRAME_DTYPE.itemsize))
    rec_dtype = np.dtype(
        [("opcode", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"),
         ("log_time", "<u8"), ("publish_time", "<u8"), ("data", raw)]
    )
    t0 = time.perf_counter()
    with open(path, "wb") as fh:
        w = Writer(fh, use_chunking=False, compression=CompressionType.NONE,
                   index_types=IndexType.METADATA)
        w.start()
        s = w.register_schema("frame", "x", b"")
        c = w.register_channel("/avatar/0", "x", s)
        w.flush()
        for i in range(0, len(frames), 240):
            arr = frames[i : i + 240]
            rec = np.empty(len(arr), dtype=rec_dtype)
            rec["opcode"] = Opcode.MESSAGE
            rec["length"] = 22 + FRAME_DTYPE.itemsize
            rec["channel"] = c
            rec["sequence"] = arr["frame"] & 0xFFFFFFFF
            rec["log_time"] = arr["recv_wall_ns"]
            rec["publish_time"] = arr["recv_wall_ns"]
            rec["data"] = arr.view(raw)
            fh.write(rec.view(np.uint8).data)
            fh.flush()
        w.finish()
    return len(frames) / (time.perf_counter() - t0)


def mcap_ours(frames: np.ndarray, path: Path, compression: str = "none") -> float:
    from mocapstream.capture.mcap import McapWriter

    t0 = time.perf_counter()
    with McapWriter(path, overwrite=True, compression=compression) as w:
        for i in range(0, len(frames), 240):
            w.write(frames[i : i + 240])
            w.flush()  # as the recorder does: each flush closes a chunk
    return len(frames) / (time.perf_counter() - t0)


def mcap_read(path: Path) -> float:
    """``read_mcap`` of a whole capture into ``FRAME_DTYPE`` batches, frames/s."""
    from mocapstream.capture.mcap import read_mcap

    t0 = time.perf_counter()
    n = sum(len(b) for b in read_mcap(path, batch_size=4096))
    return n / (time.perf_counter() - t0)


def mcap_package_read(path: Path) -> float:
    """The mcap package's reader (CRCs validated), a message object per frame (baseline)."""
    from mcap.reader import make_reader

    t0 = time.perf_counter()
    with open(path, "rb") as fh:
        n = sum(1 for _ in make_reader(fh, validate_crcs=True).iter_messages(
            log_time_order=False))
    return n / (time.perf_counter() - t0)


class _ListSource:
    def __init__(self, frames: np.ndarray, batch: int) -> None:
        self.frames, self.batch, self.pos = frames, batch, 0

    async def read(self, n: int = 1024, timeout: float | None = None) -> np.ndarray:
        b = self.frames[self.pos : self.pos + min(n, self.batch)]
        self.pos += len(b)
        return b.copy()


def recorder_rate(frames: np.ndarray, path: Path, compression: str = "none") -> float:
    from mocapstream.capture.recorder import open_sink, record

    if path.exists():
        path.unlink()
    for p in path.parent.glob(path.name.split(".")[0] + ".avatar*"):
        p.unlink()
    sink = open_sink(path, overwrite=True, compression=compression)
    t0 = time.perf_counter()
    summary = asyncio.run(record(_ListSource(frames, 240), sink))
    dt = time.perf_counter() - t0
    assert summary["frames_written"] == len(frames)
    return len(frames) / dt


def live_recording(
    capture: Path, out: Path, performers: int, rate: float, seconds: float,
    compression: str = "none",
) -> dict:
    """``mocapstream replay`` (another process) of ``performers`` avatars at ``rate`` Hz over UDP
    -> Receiver -> recorder (block policy, writer thread) -> ``out``; counts what arrived."""

    async def go() -> dict:
        from mocapstream import Receiver
        from mocapstream.capture.recorder import open_sink, record, source_summary

        async with Receiver(udp=("127.0.0.1", 0)) as rx:
            port = rx.bound_address[1]
            sub = rx.subscribe(policy="block")
            sink = open_sink(out, overwrite=True, compression=compression)
            n = int(performers * rate * seconds)
            stop = asyncio.Event()
            task = asyncio.create_task(
                record(sub, sink, stop=stop, summary_extra=lambda: source_summary(rx.stats()))
            )
            proc = await asyncio.create_subprocess_exec(
                *MOCAP,
                "replay",
                *[str(capture)] * performers,
                "--udp",
                f"127.0.0.1:{port}",
                "--fps",
                str(rate),
                "--frames",
                str(int(rate * seconds)),
                "--loop",
                "--quiet",
                stdout=asyncio.subprocess.DEVNULL,
            )
            await proc.wait()
            # the sender is done: wait until nothing more arrives and the recorder has taken
            # everything the receiver holds, then stop it
            last = -1
            while rx.frames != last or sub.available():
                last = rx.frames
                await asyncio.sleep(0.3)
            stop.set()
            summary = await task
            summary["expected"] = n
            summary["received"] = rx.frames
            return summary

    for p in out.parent.glob(out.name.split(".")[0] + "*"):
        p.unlink()
    return asyncio.run(go())


# ---- main --------------------------------------------------------------------------------------


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--rates", default="30000,50000,60000,70000", help="paced rates to try (frames/s)"
    )
    ap.add_argument("--seconds", type=float, default=3.0, help="seconds per paced rate")
    ap.add_argument("--record-frames", type=int, default=40_000)
    ap.add_argument("--live-seconds", type=float, default=5.0, help="live recording seconds")
    ap.add_argument("--quick", action="store_true", help="one rate, fewer frames")
    ap.add_argument("--only", choices=("zmq", "recording", "live"),
                    help="run one section (recording: MCAP/CSV writing and MCAP reading)")
    ap.add_argument("--_subscriber", nargs="+", help=argparse.SUPPRESS)
    ap.add_argument("--_raw_subscriber", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--_sender", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._subscriber:
        subscriber_main(args._subscriber[0], int(args._subscriber[1]), idle=3.0,
                        curve=args._subscriber[2:])
        return 0
    if args._sender:
        sender_main(int(args._sender[0]), float(args._sender[1]), int(args._sender[2]))
        return 0
    if args._raw_subscriber:
        raw_subscriber_main(args._raw_subscriber[0], int(args._raw_subscriber[1]))
        return 0
    rates = [int(r) for r in args.rates.split(",")]
    if args.quick:
        rates, args.seconds, args.record_frames, args.live_seconds = [50_000], 2.0, 15_000, 3.0
    import logging

    from mocapstream.synth import generate

    # the recording benchmark's source is infinitely fast: the recorder's "disk is not keeping
    # up" warnings are expected there
    logging.getLogger("mocapstream.record").setLevel(logging.ERROR)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_fanout_") as d:
        tmp = Path(d)
        capture = capture_file(tmp)
        if args.only in (None, "zmq"):
            print("== ZeroMQ: UDP sender -> receiver + publisher -> subscriber process ==")
            base = zmq_raw_baseline(100_000)
            print(
                f"baseline raw pyzmq PUB->SUB, 4808-byte messages: {base['rate']:,.0f} msg/s "
                f"({base['lost']} lost of 100000)"
            )
            keys = make_keys(tmp)
            best = {"plain": 0.0, "curve": 0.0}
            for rate in rates:
                got = {}
                for mode in ("plain", "curve"):  # alternately, at each rate
                    r = got[mode] = zmq_end_to_end(tmp, capture, rate, args.seconds,
                                                   keys if mode == "curve" else None)
                    ok = r["gaps"] == 0 and r["dropped"] == 0 and r["missing"] == 0
                    r["ok"] = ok
                    if ok:
                        best[mode] = max(best[mode], r["rate"])
                    print(
                        f"{mode:<5} paced {rate:>7,}/s (sent at {r['send_rate']:,.0f}/s): "
                        f"delivered {r['frames']:,} of {r['expected']:,} "
                        f"at {r['rate']:,.0f} frames/s; gaps {r['gaps']}, zmq dropped "
                        f"{r['dropped']}, missing {r['missing']} {'OK' if ok else 'LOSS'} "
                        f"(ratio to raw baseline {r['rate'] / base['rate']:.2f})"
                    )
                    r["us_pub"] = 1e6 * r["cpu_publish_s"] / max(r["frames"], 1)
                    r["us_sub"] = 1e6 * r["cpu_subscriber_s"] / max(r["frames"], 1)
                    print(
                        f"      CPU: receiver+publisher {r['cpu_publish_s']:.2f} s, "
                        f"subscriber {r['cpu_subscriber_s']:.2f} s for {r['frames']:,} frames "
                        f"({r['us_pub']:.1f} + {r['us_sub']:.1f} us/frame)"
                    )
                p, c = got["plain"], got["curve"]
                print(
                    f"  CURVE / plain at {rate:,}/s: frames/s {c['rate'] / max(p['rate'], 1):.2f}, "
                    f"CPU per frame publisher {c['us_pub'] / max(p['us_pub'], 1e-9):.2f}, "
                    f"subscriber {c['us_sub'] / max(p['us_sub'], 1e-9):.2f}"
                )
            print(f"highest zero-gap rate through ZeroMQ: plain {best['plain']:,.0f} frames/s, "
                  f"CURVE {best['curve']:,.0f} frames/s (goal >= 50,000); machine load "
                  f"{os.getloadavg()[0]:.2f} (1 min)")

        if args.only in (None, "recording"):
            print("== recording (to a temporary directory) ==")
            n = args.record_frames
            frames = generate(min(n, 4800), 240.0, seed=2)
            reps = -(-n // len(frames))
            frames = np.concatenate([frames] * reps)[:n]
            frames["frame"] = np.arange(n)
            frames["recv_wall_ns"] = time.time_ns() + np.arange(n) * 416_667
            # alternate the writers three times; medians (the machine is noisy)
            comps = ("none", "zstd", "lz4")
            kinds = [
                ("base", "mcap.Writer unchunked (baseline)", lambda p: mcap_baseline(frames, p)),
                ("legacy", "old unchunked numpy writer (no CRCs)",
                 lambda p: mcap_unchunked_numpy(frames, p)),
            ]
            for c in comps:
                kinds.append((f"pkg-{c}", f"mcap.Writer chunked+CRC, {c}",
                              lambda p, c=c: mcap_baseline(frames, p, c)))
                kinds.append((f"ours-{c}", f"McapWriter chunked+CRC, {c}",
                              lambda p, c=c: mcap_ours(frames, p, c)))
                kinds.append((f"rec-{c}", f"recorder -> MCAP (flush 0.5 s), {c}",
                              lambda p, c=c: recorder_rate(frames, p, c)))
            runs: dict[str, list[float]] = {k: [] for k, _, _ in kinds}
            sizes: dict[str, int] = {}
            for _ in range(3):
                for key, _, fn in kinds:
                    path = tmp / f"{key}.mcap"
                    runs[key].append(fn(path))
                    sizes[key] = path.stat().st_size
                    path.unlink()
            print(f"{n:,} frames of 4808 bytes, a flush every 240 frames; median of 3; "
                  f"machine load {os.getloadavg()[0]:.2f} (1 min)")
            base_mcap = float(np.median(runs["base"]))
            for key, label, _ in kinds:
                rate = float(np.median(runs[key]))
                print(
                    f"{label:<40} {rate:>9,.0f} frames/s {sizes[key] / n:>7,.0f} B/frame  "
                    f"{rate / base_mcap:5.2f} of baseline, {rate / 2400:5.1f}x real time "
                    "(10 x 240 Hz; goal >= 5)"
                )
            print(f"reading {n:,} frames (read_mcap, batches of 4096); median of 3")
            for c in comps:
                path = tmp / f"read-{c}.mcap"
                mcap_ours(frames, path, c)
                reads = [mcap_read(path) for _ in range(3)]
                line = f"read_mcap, {c:<5} {float(np.median(reads)):>9,.0f} frames/s"
                if c == "none":
                    pkg = float(np.median([mcap_package_read(path) for _ in range(3)]))
                    line += f"  (mcap.reader iter_messages, CRCs checked: {pkg:,.0f} frames/s)"
                print(line)
                path.unlink()
            ncsv = min(n, 12_000)
            csv_rate = recorder_rate(frames[:ncsv], tmp / "rec.csv")
            print(
                f"recorder -> CSV:                            {csv_rate:,.0f} frames/s "
                f"({csv_rate / 2400:.1f}x real time for 10 performers at 240 Hz; goal >= 1)"
            )
            csvgz = recorder_rate(frames[: ncsv // 2], tmp / "rec.csv.gz")
            print(
                f"recorder -> CSV.gz:                         {csvgz:,.0f} frames/s "
                f"({csvgz / 2400:.1f}x real time)"
            )
        if args.only in (None, "live"):
            print(
                f"== live: replay 10 performers at 240 Hz -> receiver -> recorder, "
                f"{args.live_seconds} s =="
            )
            live = [("live.csv", "none"), ("live.csv.gz", "none"), ("live.mcap", "none"),
                    ("live.mcap", "zstd"), ("live.mcap", "lz4")]
            for name, comp in live:
                r = live_recording(capture, tmp / name, 10, 240.0, args.live_seconds, comp)
                if name.endswith(".mcap"):
                    name = f"{name} {comp}"
                ok = r["frames_written"] == r["received"] and not r["skipped_by_receiver"]
                print(
                    f"{name:<15} written {r['frames_written']:,} of {r['received']:,} received "
                    f"({r['expected']:,} sent; UDP gaps {r.get('gaps')}), skipped by the receiver "
                    f"{r['skipped_by_receiver']}, max queued {r['max_queued_frames']}: "
                    f"{'kept up in real time' if ok else 'DID NOT KEEP UP'}"
                )
    print(f"(total {time.perf_counter() - started:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

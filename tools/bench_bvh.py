"""Benchmark the BVH codecs: frames/s for decode and encode, against plain struct / str baselines
measured in the same run (compare the ratios; absolute figures vary a lot on shared machines).

    python tools/bench_bvh.py [--seconds 0.3] [--repeat 5] [--write-frames 2048]

Goal (issue 3): BVH binary decode at least 200,000 frames/s on one core. The BVH motion file
writer (``write_bvh``, issue 17) is measured against our CSV writer on the same records, both
writing a plain file to a temporary directory.
"""

from __future__ import annotations

import argparse
import struct
import time
from collections.abc import Callable

import numpy as np

from mocapstream.codecs import bvh, bvh_string
from mocapstream.codecs.bvh_convert import frames_to_poses

HEADER = struct.Struct("<H4BHBBI32sIIIIH")


def rate(fn: Callable[[], object], frames_per_call: int, seconds: float, repeat: int) -> float:
    """Best-of-``repeat`` frames/s, each run lasting about ``seconds``."""
    n = 1
    while True:  # calibrate
        t = time.perf_counter()
        for _ in range(n):
            fn()
        dt = time.perf_counter() - t
        if dt > seconds / 4:
            break
        n *= 4
    n = max(1, int(n * seconds / dt))
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, time.perf_counter() - t)
    return n * frames_per_call / best


def struct_decoder(with_disp: bool) -> Callable[[bytes], tuple]:
    """The plain baseline: header and floats with struct.unpack, no checks."""
    floats = struct.Struct(f"<{bvh.payload_floats(with_disp, False)}f")

    def decode(data: bytes) -> tuple:
        return HEADER.unpack_from(data, 0), floats.unpack_from(data, 64)

    return decode


def struct_encoder(with_disp: bool, values: tuple) -> Callable[[], bytes]:
    fmt = struct.Struct(f"<H4BHBBI32sIIIIH{len(values)}f")

    def encode() -> bytes:
        return fmt.pack(0xDDFF, 1, 0, 1, 1, len(values), int(with_disp), 0, 0, b"Av", 1, 0, 0, 0,
                        0xEEFF, *values)

    return encode


def file_writers(n: int, seconds: float, repeat: int) -> list[tuple[str, float, float]]:
    """``write_bvh`` to a plain .bvh (without and with displacement, median offsets), against
    ``write_csv`` of the same records to a plain .csv."""
    import tempfile
    from pathlib import Path

    from mocapstream.capture.bvh_writer import write_bvh
    from mocapstream.capture.csv import write_csv
    from mocapstream.capture.synthetic import synthetic_frames

    frames = synthetic_frames(n / 60.0, 60.0)[0]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        base = rate(lambda: write_csv(out / "b.csv", frames, overwrite=True), n, seconds, repeat)
        for disp in (False, True):
            ours = rate(lambda d=disp: write_bvh(out / "a.bvh", frames, displacement=d,
                                                 overwrite=True, rate_hz=60.0),
                        n, seconds, repeat)
            rows.append((f"write_bvh file (disp {'on' if disp else 'off'}), {n} frames", ours,
                         base))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=0.3, help="per measurement run")
    parser.add_argument("--repeat", type=int, default=5, help="runs per figure (best is kept)")
    parser.add_argument("--write-frames", type=int, default=2048,
                        help="records per file for the BVH file writer (default 2048)")
    args = parser.parse_args(argv)
    s, r = args.seconds, args.repeat

    from mocapstream import synth

    frames = synth.generate(64, seed=1)
    poses = frames_to_poses(frames, avatar_name="Bench")
    pose = poses[0]
    rows: list[tuple[str, float, float]] = []

    for disp in (True, False):
        label = "disp on " if disp else "disp off"
        data = bvh.encode(pose, with_disp=disp)
        base = struct_decoder(disp)
        base_rate = rate(lambda d=data, b=base: b(d), 1, s, r)
        rows.append((f"bvh decode ({label}) -> Pose", rate(lambda d=data: bvh.decode(d), 1, s, r),
                     base_rate))
        rows.append((f"bvh decode ({label}) + Pose.quat",
                     rate(lambda d=data: bvh.decode(d)[0].quat, 1, s, r), base_rate))
        out = np.zeros(32, bvh.POSE_DTYPE)
        rows.append((f"bvh decode_into ({label}), 1 frame/call",
                     rate(lambda d=data, o=out: bvh.decode_into(d, o), 1, s, r), base_rate))
        rows.append((f"bvh decode_into ({label}), 1 frame/call, no quat",
                     rate(lambda d=data, o=out: bvh.decode_into(d, o, with_quat=False), 1, s, r),
                     base_rate))
        batch = b"".join(bvh.encode(p, with_disp=disp) for p in poses[:32])
        rows.append((f"bvh decode_into ({label}), 32 frames/call",
                     rate(lambda d=batch, o=out: bvh.decode_into(d, o), 32, s, r), base_rate))
        values = struct_decoder(disp)(data)[1]
        enc_base = rate(struct_encoder(disp, values), 1, s, r)
        rows.append((f"bvh encode ({label})",
                     rate(lambda p=pose, w=disp: bvh.encode(p, with_disp=w), 1, s, r), enc_base))

    legacy = bvh.encode(pose, header="bvh-legacy", with_disp=False)
    legacy_base = struct_decoder(False)
    rows.append(("bvh-legacy decode (disp off) -> Pose",
                 rate(lambda d=legacy: bvh.decode(d), 1, s, r),
                 rate(lambda d=legacy: legacy_base(d), 1, s, r)))

    text = bvh_string.encode(pose)
    text_base = rate(lambda t=text: [float(v) for v in t.split()[2:-1]], 1, s, r)
    rows.append(("bvh-string decode (disp on)", rate(lambda t=text: bvh_string.decode(t), 1, s, r),
                 text_base))
    values = [float(v) for v in text.split()[2:-1]]
    rows.append(("bvh-string encode (disp on)", rate(lambda: bvh_string.encode(pose), 1, s, r),
                 rate(lambda v=values: " ".join(map(repr, v)).encode(), 1, s, r)))
    rows.append(("bvh-string encode (disp on, 6 decimals)",
                 rate(lambda: bvh_string.encode(pose, decimals=6), 1, s, r),
                 rate(lambda v=values: " ".join(f"{x:.6f}" for x in v).encode(), 1, s, r)))

    rows += file_writers(args.write_frames, s, r)

    width = max(len(n) for n, _, _ in rows)
    print(f"{'codec':<{width}}  {'frames/s':>10}  {'baseline/s':>10}  ratio")
    for name, ours, base in rows:
        print(f"{name:<{width}}  {ours:>10,.0f}  {base:>10,.0f}  {ours / base:5.2f}")
    goal = next(o for n, o, _ in rows if n.startswith("bvh decode (disp on ) -> Pose"))
    print(f"goal: BVH binary decode >= 200,000 frames/s: {'met' if goal >= 2e5 else 'NOT met'} "
          f"({goal:,.0f})")
    print("baselines: struct.unpack of header + floats (decode), struct.pack (encode), "
          "str.split + float (string decode), repr/format join (string encode), our CSV "
          "writer on the same records (BVH file write)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

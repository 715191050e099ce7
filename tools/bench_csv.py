"""Capture CSV speed: our reader and writer next to numpy.loadtxt / numpy.savetxt, same run.

    python tools/bench_csv.py                 # 10,000 frames, best of 2 (about 30 s here)
    python tools/bench_csv.py --frames 50000 --repeat 3 --gzip

Builds a capture of random but realistic values (unit quaternions, gyro in rad/s, gravity-sized
accelerations, positions in metres, a few Lost = 1), writes it with ``write_csv`` and with
``np.savetxt(fmt="%.7g")``, reads our file with ``read_csv`` and ``np.loadtxt(delimiter=",",
skiprows=1)``, and prints rows/s and ratios. It also writes in 240-row batches through
``CsvWriter`` and through ``create_capture`` (how a recorder writes) and says whether that
sustains 10 performers x 240 Hz, and reads through ``open_capture`` (how replay, convert and the
library read) next to ``read_csv``.
The machine is shared and noisy: compare the ratios, which are measured in the same run.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mocapstream.capture.csv import CsvWriter, read_csv, write_csv
from mocapstream.capture.csv_columns import FIELD_SLICES, N_COLUMNS, column_names
from mocapstream.capture.open import create_capture, open_capture
from mocapstream.record import FRAME_DTYPE

REALTIME_ROWS_PER_S = 10 * 240  # 10 performers at 240 Hz


def build_capture(n: int, seed: int = 0) -> np.ndarray:
    """Smooth random motion with the magnitudes of a real capture (not the synth module)."""
    rng = np.random.default_rng(seed)
    out = np.zeros(n, dtype=FRAME_DTYPE)
    out["frame"] = np.arange(n)
    t = np.arange(n, dtype=np.float64)[:, None, None] / 240.0
    phase = rng.uniform(0, 2 * np.pi, (1, 59, 4))
    freq = rng.uniform(0.3, 2.0, (1, 59, 4))
    for name in ("sensor_quat", "bone_quat"):
        q = np.sin(2 * np.pi * freq * t + phase) + rng.normal(0, 0.01, (n, 59, 4))
        out[name] = q / np.linalg.norm(q, axis=-1, keepdims=True)
    out["sensor_gyro"] = rng.normal(0, 1.5, (n, 59, 3))
    out["sensor_acce"] = rng.normal(0, 2.0, (n, 59, 3)) + np.array([0.0, 9.81, 0.0])
    out["joint_velo"] = rng.normal(0, 0.8, (n, 59, 3))
    out["joint_posi"] = (
        rng.uniform(-1.0, 1.0, (1, 59, 3))
        + np.array([0.0, 1.0, 0.0])
        + np.cumsum(rng.normal(0, 0.002, (n, 59, 3)), axis=0)
    )
    out["lost"] = rng.random((n, 59)) < 0.01
    return out


def as_matrix(frames: np.ndarray) -> np.ndarray:
    """The same records as the (n, 1240) float matrix numpy.savetxt writes."""
    n = len(frames)
    m = np.empty((n, N_COLUMNS), dtype=np.float64)
    m[:, 0] = frames["frame"]
    seg = m[:, 1:].reshape(n, 59, 21)
    seg[:, :, 0] = frames["lost"]
    for name, first, count in FIELD_SLICES:
        seg[:, :, 1 + first : 1 + first + count] = frames[name]
    return m


def timed(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10_000, help="rows in the capture")
    parser.add_argument("--repeat", type=int, default=2, help="best of N for each measurement")
    parser.add_argument("--gzip", action="store_true", help="also time .csv.gz (level 1) writes")
    parser.add_argument(
        "--variants",
        action="store_true",
        help="also time captures with Lost unknown and with NaN sensor fields (BVH sources)",
    )
    parser.add_argument(
        "--dir", type=Path, default=None, help="where to write (default: a tmp dir)"
    )
    args = parser.parse_args(argv)
    n = args.frames
    if n < 1:
        parser.error("--frames must be >= 1")

    frames = build_capture(n)
    matrix = as_matrix(frames)
    header = ",".join(column_names())
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        ours = Path(tmp) / "ours.csv"
        theirs = Path(tmp) / "savetxt.csv"

        def write_ours() -> None:
            write_csv(ours, frames, overwrite=True)

        def write_savetxt() -> None:
            np.savetxt(theirs, matrix, fmt="%.7g", delimiter=",", header=header, comments="")

        def write_batched() -> None:
            with CsvWriter(ours, overwrite=True) as w:
                for i in range(0, n, 240):
                    w.write(frames[i : i + 240])

        def write_sink() -> None:
            with create_capture(ours, overwrite=True) as sink:
                for i in range(0, n, 240):
                    sink.write(frames[i : i + 240])

        def read_ours(path: Path) -> int:
            return sum(len(b) for b in read_csv(path))

        def read_api(path: Path) -> int:
            with open_capture(path) as cap:
                return sum(len(b) for b in cap.frames())

        t_w = timed(write_ours, args.repeat)
        t_s = timed(write_savetxt, args.repeat)
        t_wb = timed(write_batched, args.repeat)
        t_ws = timed(write_sink, args.repeat)
        t_r = timed(lambda: read_ours(ours), args.repeat)
        t_ra = timed(lambda: read_api(ours), args.repeat)
        t_l = timed(
            lambda: np.loadtxt(ours, delimiter=",", skiprows=1, dtype=np.float64), args.repeat
        )
        # the general path: a file in another writer's number format
        t_r2 = timed(lambda: read_ours(theirs), args.repeat)
        t_l2 = timed(
            lambda: np.loadtxt(theirs, delimiter=",", skiprows=1, dtype=np.float64), args.repeat
        )
        size_ours = ours.stat().st_size
        size_theirs = theirs.stat().st_size
        t_gz = None
        if args.gzip:
            gz = Path(tmp) / "ours.csv.gz"

            def write_gz() -> None:
                with CsvWriter(gz, overwrite=True) as w:
                    for i in range(0, n, 240):
                        w.write(frames[i : i + 240])

            t_gz = timed(write_gz, args.repeat)
            size_gz = gz.stat().st_size
        variants = []
        if args.variants:
            unknown = frames.copy()
            unknown["lost"] = 255
            bvh_like = unknown.copy()
            for name in ("sensor_quat", "sensor_gyro", "sensor_acce", "joint_velo"):
                bvh_like[name] = np.nan
            for label, data in (
                ("Lost unknown", unknown),
                ("Lost unknown + NaN sensors", bvh_like),
            ):
                path = Path(tmp) / "variant.csv"

                def write_variant(data=data, path=path) -> None:
                    with CsvWriter(path, overwrite=True) as w:
                        for i in range(0, n, 240):
                            w.write(data[i : i + 240])

                tw = timed(write_variant, args.repeat)
                tr = timed(lambda path=path: read_ours(path), args.repeat)
                variants.append((label, tw, tr))

    def rate(t: float) -> float:
        return n / t

    print(
        f"capture: {n} frames x {N_COLUMNS} columns; numpy {np.__version__}, "
        f"Python {sys.version.split()[0]}, {os.cpu_count()} CPUs"
    )
    print(
        f"files: ours {size_ours / n:,.0f} bytes/row, savetxt %.7g {size_theirs / n:,.0f} bytes/row"
    )
    print()
    print("write                                    rows/s    vs savetxt")
    print(f"  np.savetxt(fmt='%.7g')             {rate(t_s):>10,.0f}      1.00x")
    print(f"  write_csv (one call)               {rate(t_w):>10,.0f}    {t_s / t_w:>6.2f}x")
    print(f"  CsvWriter, 240-row batches         {rate(t_wb):>10,.0f}    {t_s / t_wb:>6.2f}x")
    print(f"  create_capture, 240-row batches    {rate(t_ws):>10,.0f}    {t_s / t_ws:>6.2f}x")
    if t_gz is not None:
        print(
            f"  CsvWriter .csv.gz, 240-row batches {rate(t_gz):>10,.0f}    {t_s / t_gz:>6.2f}x"
            f"   ({size_gz / n:,.0f} bytes/row)"
        )
    print("read                                     rows/s    vs loadtxt")
    print(f"  np.loadtxt (our file)              {rate(t_l):>10,.0f}      1.00x")
    print(f"  read_csv (our file)                {rate(t_r):>10,.0f}    {t_l / t_r:>6.2f}x")
    print(f"  open_capture().frames() (our file) {rate(t_ra):>10,.0f}    {t_l / t_ra:>6.2f}x")
    print(f"  np.loadtxt (savetxt's file)        {rate(t_l2):>10,.0f}      1.00x")
    print(f"  read_csv (savetxt's file)          {rate(t_r2):>10,.0f}    {t_l2 / t_r2:>6.2f}x")
    for label, tw, tr in variants:
        print(
            f"  {label}: write {rate(tw):,.0f} rows/s, read {rate(tr):,.0f} rows/s "
            "(no numpy baseline: loadtxt cannot read empty fields)"
        )
    print()
    need = REALTIME_ROWS_PER_S
    for label, t in (("CsvWriter .csv", t_wb), ("CsvWriter .csv.gz", t_gz)):
        if t is None:
            continue
        ok = rate(t) >= need
        print(
            f"real time, 10 performers x 240 Hz = {need} rows/s, {label}: "
            f"{'yes' if ok else 'NO'} ({rate(t) / need:.1f}x; "
            f"{100 * need / rate(t):.0f} % of one core)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

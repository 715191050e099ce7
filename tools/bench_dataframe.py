"""The pandas / Parquet path's speed and memory, next to pandas' own ``read_csv`` in the same run.

    python tools/bench_dataframe.py                  # 6,000 frames, best of 2
    python tools/bench_dataframe.py --frames 20000 --repeat 3
    python tools/bench_dataframe.py --memory         # peak memory of convert, N and 10 N frames

Speed: a synthetic capture (``capture.synthetic``: Lost bursts, receive times) of ``--frames``
records is written as MCAP and as an uncompressed CSV; then rows/s of ``to_dataframe``,
``from_dataframe``, writing Parquet (``create_capture``), ``convert`` MCAP -> Parquet, reading
Parquet back (``open_capture``, and ``pandas.read_parquet``), and ``pandas.read_csv`` of the
CSV, with each figure's ratio to ``read_csv``. The machine is shared and noisy: compare ratios.

Memory (``--memory``): ``convert`` MCAP -> Parquet of N and of 10 N frames, each in a fresh
process, which reports its peak growth over its state before the conversion: anonymous RSS
(sampled every 5 ms: what the process allocated), RSS (``ru_maxrss``, which also counts the
pages of the MCAP input it maps), tracemalloc's peak (Python and numpy allocations) and
pyarrow's pool peak (arrow buffers).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def speed(n: int, repeat: int) -> None:
    import pandas as pd

    import mocapstream
    from mocapstream.capture.parquet import ParquetCaptureReader
    from mocapstream.capture.synthetic import synthetic_frames

    frames = synthetic_frames(n / 60, 60, lost_bursts=max(1, n // 600))[0]
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        mcap, csv, pqt = d / "take.mcap", d / "take.csv", d / "take.parquet"
        for path in (mcap, csv):
            with mocapstream.create_capture(path) as sink:
                sink.write(frames)
        df_holder = {}

        def to_df() -> None:
            df_holder["df"] = mocapstream.to_dataframe(frames)

        def write_parquet() -> None:
            with mocapstream.create_capture(pqt, overwrite=True) as sink:
                for i in range(0, n, 4096):
                    sink.write(frames[i:i + 4096])

        def read_parquet() -> None:
            with ParquetCaptureReader(pqt) as r:
                for _ in r.frames(4096):
                    pass

        results = {
            "pandas.read_csv (baseline)": best(lambda: pd.read_csv(csv), repeat),
            "to_dataframe": best(to_df, repeat),
            "from_dataframe": best(lambda: mocapstream.from_dataframe(df_holder["df"]), repeat),
            "Parquet write (create_capture)": best(write_parquet, repeat),
            "convert MCAP -> Parquet": best(
                lambda: mocapstream.convert(mcap, pqt, overwrite=True), repeat),
            "Parquet read (open_capture)": best(read_parquet, repeat),
            "pandas.read_parquet": best(lambda: pd.read_parquet(pqt), repeat),
        }
        sizes = {p.name: p.stat().st_size for p in (mcap, csv, pqt)}
    base = results["pandas.read_csv (baseline)"]
    print(f"{n} frames (59 segments, 1243 columns), best of {repeat}; load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    for name, t in results.items():
        print(f"  {name:<32} {n / t:>10,.0f} rows/s   {base / t:6.1f} x read_csv")
    print("  sizes: " + ", ".join(f"{k} {v / 1e6:.1f} MB" for k, v in sizes.items()))


CHILD = r"""
import json, resource, sys, threading, tracemalloc
import pyarrow, pandas, mocapstream
from mocapstream.capture import parquet  # everything imported before the baseline

def anon():  # anonymous resident memory: the MCAP reader's mmap of its input is file pages
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) for l in f if l.startswith("RssAnon:"))

peak_anon, done = [anon()], threading.Event()
def sample():
    while not done.wait(0.005):
        peak_anon.append(anon())
base_anon = peak_anon[0]
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
threading.Thread(target=sample, daemon=True).start()
tracemalloc.start()
mocapstream.convert(sys.argv[1], sys.argv[2], overwrite=True)
peak = tracemalloc.get_traced_memory()[1]
done.set()
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"rss_growth_kb": after - before, "rss_peak_kb": after,
                  "anon_growth_kb": max(peak_anon) - base_anon, "tracemalloc_peak": peak,
                  "arrow_pool_peak": pyarrow.default_memory_pool().max_memory()}))
"""

MAKE = r"""
import sys
import numpy as np
from mocapstream import create_capture
from mocapstream.capture.synthetic import synthetic_frames
n = int(sys.argv[2])
with create_capture(sys.argv[1], overwrite=True) as sink:
    for start in range(0, n, 6000):  # bounded here too: the child measures only convert
        k = min(6000, n - start)
        f = synthetic_frames(k / 60, 60, lost_bursts=max(1, k // 600), seed=start)[0]
        f["frame"] += start
        sink.write(f)
"""


def memory(n: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        rows = []
        for size in (n, 10 * n):
            src, dst = Path(tmp) / f"t{size}.mcap", Path(tmp) / f"t{size}.parquet"
            subprocess.run([sys.executable, "-c", MAKE, str(src), str(size)], check=True)
            t = time.perf_counter()
            out = subprocess.run([sys.executable, "-c", CHILD, str(src), str(dst)], check=True,
                                 capture_output=True, text=True)
            took = time.perf_counter() - t
            r = json.loads(out.stdout)
            rows.append((size, src.stat().st_size, dst.stat().st_size, r, took))
            src.unlink()
            dst.unlink()
    print(f"convert MCAP -> Parquet, each in a fresh process; load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    for size, s_in, s_out, r, took in rows:
        print(f"  {size:>7} frames ({s_in / 1e6:7.1f} MB MCAP -> {s_out / 1e6:6.1f} MB): "
              f"peak anonymous RSS +{r['anon_growth_kb'] / 1024:6.1f} MB, peak RSS "
              f"+{r['rss_growth_kb'] / 1024:6.1f} MB (with the input's mmap), tracemalloc peak"
              f" {r['tracemalloc_peak'] / 1e6:6.1f} MB, arrow pool peak "
              f"{r['arrow_pool_peak'] / 1e6:6.1f} MB, {took:.1f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=6000)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--memory", action="store_true", help="measure convert's peak memory")
    args = ap.parse_args()
    if args.memory:
        memory(args.frames)
    else:
        speed(args.frames, args.repeat)


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()

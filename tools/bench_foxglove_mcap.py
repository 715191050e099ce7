"""What ``--foxglove`` costs an MCAP conversion: frames/s and file size with and without it,
same run, same input.

    python tools/bench_foxglove_mcap.py                  # the bundled fixture + 60 s at 240 Hz
    python tools/bench_foxglove_mcap.py --seconds 120 --repeat 3

Inputs: ``fixtures/walk-240hz-lost.csv.gz`` (360 frames) and a synthetic walk from
``mocapstream.synth`` written to a ``.csv.gz`` (``--seconds`` at 240 Hz). Each is converted to
MCAP by ``mocapstream.convert`` (the library call ``convert IN OUT.mcap`` makes), alternately
without and with ``foxglove=True``; best of ``--repeat``. The machine is shared and noisy:
compare the ratio, measured in the same run. Prints the load average too.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from mocapstream.capture.convert import convert
from mocapstream.capture.open import create_capture
from mocapstream.synth import generate

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "walk-240hz-lost.csv.gz"


def synthetic(path: Path, seconds: float) -> Path:
    frames = generate(int(seconds * 240), 240.0, seed=1)
    with create_capture(path, overwrite=True) as sink:
        for i in range(0, len(frames), 4096):
            sink.write(frames[i : i + 4096])
    return path


def run(src: Path, tmp: Path, repeat: int) -> dict:
    best: dict[bool, tuple[float, int, int]] = {}
    for _ in range(repeat):
        for fox in (False, True):
            out = tmp / f"out-{int(fox)}.mcap"
            t = time.perf_counter()
            summary = convert(src, out, overwrite=True, foxglove=fox)
            dt = time.perf_counter() - t
            if fox not in best or dt < best[fox][0]:
                best[fox] = (dt, summary["frames"], out.stat().st_size)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="synthetic take at 240 Hz")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} "
          f"({os.cpu_count()} CPUs)")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        inputs = [("fixture walk-240hz-lost.csv.gz", FIXTURE),
                  (f"synth {args.seconds:g} s at 240 Hz (.csv.gz)",
                   synthetic(tmp / f"synth-240hz-{args.seconds:g}s.csv.gz", args.seconds))]
        for label, src in inputs:
            best = run(src, tmp, args.repeat)
            (t0, n, s0), (t1, _, s1) = best[False], best[True]
            print(f"{label}: {n} frames")
            print(f"  lossless only : {n / t0:10,.0f} frames/s  {s0 / 1e6:8.2f} MB "
                  f"({s0 / n:,.0f} B/frame)")
            print(f"  + --foxglove  : {n / t1:10,.0f} frames/s  {s1 / 1e6:8.2f} MB "
                  f"({s1 / n:,.0f} B/frame)")
            print(f"  ratio         : {t1 / t0:.2f}x the time, {s1 / s0:.2f}x the size; "
                  f"{n / t1 / 240:.0f}x real time for one performer at 240 Hz")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()

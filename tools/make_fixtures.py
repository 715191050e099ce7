"""Write the bundled captures in fixtures/ from mocapstream.synth, byte for byte reproducibly.

    python tools/make_fixtures.py            # (re)write fixtures/*.csv.gz
    python tools/make_fixtures.py --check    # regenerate in a temporary dir, compare bytes

The CSV text comes from ``mocapstream.write_csv``; it is then gzipped here with no file name and
mtime 0 in the gzip header, so that the same numpy/zlib give the same bytes on every run.
"""

from __future__ import annotations

import argparse
import gzip
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from mocapstream import synth

FIXTURES_DIR = Path(__file__).resolve().parents[1] / "fixtures"

#: name -> arguments of ``synth.generate``. Kept short: a frame of 1240 columns gzips to ~5 KB,
#: so the two files together stay under 4 MB.
FIXTURES: dict[str, dict] = {
    # The demo's bundled capture: 6 s of walking at Axis Studio's default rate, 4 Lost bursts.
    "walk-60hz.csv.gz": {"n_frames": 360, "rate_hz": 60.0, "seed": 6},
    # 1.5 s at the suit's top rate, more Lost (4 bursts/s over the suit; seed 7 gives 5 bursts).
    "walk-240hz-lost.csv.gz": {"n_frames": 360, "rate_hz": 240.0, "seed": 7, "bursts_per_s": 4.0},
}


def build(name: str) -> np.ndarray:
    return synth.generate(**FIXTURES[name])


def write_fixture(path: Path, frames: np.ndarray) -> None:
    from mocapstream import write_csv

    with tempfile.TemporaryDirectory() as tmp:
        plain = Path(tmp) / "capture.csv"
        write_csv(plain, frames)
        with plain.open("rb") as src, path.open("wb") as raw:
            with gzip.GzipFile(filename="", mode="wb", fileobj=raw, compresslevel=9, mtime=0) as gz:
                shutil.copyfileobj(src, gz, 1 << 20)


def write_all(directory: Path) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for name in FIXTURES:
        path = directory / name
        write_fixture(path, build(name))
        out.append(path)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=FIXTURES_DIR, help="directory to write into")
    parser.add_argument("--check", action="store_true",
                        help="regenerate into a temporary directory and compare with --out")
    args = parser.parse_args(argv)
    if not args.check:
        for path in write_all(args.out):
            print(f"{path}: {path.stat().st_size:,} bytes")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        status = 0
        for path in write_all(Path(tmp)):
            committed = args.out / path.name
            same = committed.is_file() and committed.read_bytes() == path.read_bytes()
            verdict = "identical" if same else "DIFFERENT"
            print(f"{path.name}: {verdict} ({path.stat().st_size:,} bytes)")
            status |= not same
        return status


if __name__ == "__main__":
    sys.exit(main())

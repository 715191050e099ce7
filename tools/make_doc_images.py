"""Draw the pictures in docs/images/ from the bundled captures, with ``mocapstream.plot``.

    python tools/make_doc_images.py            # (re)write docs/images/plot-walk.png
    python tools/make_doc_images.py --check    # draw it again and report the size only

Small on purpose (dpi 80, a PNG under 200 kB): the repository keeps it. Needs the ``plot``
extra (matplotlib).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
IMAGES = REPO / "docs" / "images"

#: image name -> (capture in fixtures/, arguments of ``mocapstream.plot.capture``)
IMAGES_TO_MAKE: dict[str, tuple[str, dict]] = {
    # every panel the bundled 240 Hz capture has data for (it holds no receive times), the
    # snapshot inside the Head's long Lost burst
    "plot-walk.png": ("walk-240hz-lost.csv.gz", {"at": [0.75], "dpi": 80}),
}
#: Largest size of a picture the repository keeps.
MAX_BYTES = 200_000


def make(name: str, out: Path) -> int:
    from mocapstream.plot import capture

    fixture, options = IMAGES_TO_MAKE[name]
    capture(REPO / "fixtures" / fixture, out=out, overwrite=True, **options)
    return out.stat().st_size


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true",
                        help="draw into a temporary directory; say the sizes")
    args = parser.parse_args(argv)
    status = 0
    with tempfile.TemporaryDirectory() as tmp:
        for name in IMAGES_TO_MAKE:
            out = Path(tmp) / name if args.check else IMAGES / name
            out.parent.mkdir(parents=True, exist_ok=True)
            size = make(name, out)
            too_big = size > MAX_BYTES
            status |= too_big
            print(f"{'would write' if args.check else 'wrote'} {IMAGES / name}: {size} bytes"
                  + (f" (more than {MAX_BYTES}: make it smaller)" if too_big else ""))
    return status


if __name__ == "__main__":
    sys.exit(main())

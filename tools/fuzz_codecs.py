"""Fuzz every wire decoder and the Framer with random and mutated packets.

The only outcomes allowed: a decoded result, or a ``DecodeError`` subclass. Anything else
(IndexError, struct.error, MemoryError, a numpy error...) is a failure, printed with the packet.

    python tools/fuzz_codecs.py --seconds 600          # a long run
    python tools/fuzz_codecs.py --packets 100000 --seed 3

The BVH codecs (bvh, bvh_string) are fuzzed when importable. tests/test_fuzz_codecs.py runs
``run(packets=100_000)`` from this file in CI.
"""

from __future__ import annotations

import argparse
import importlib
import random
import struct
import sys
import time
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mocapstream.codecs import FORMATS, Framer, calc, calc_legacy, command
from mocapstream.errors import DecodeError
from mocapstream.record import FLOAT_FIELDS, FRAME_DTYPE, empty_frames

INTERESTING_U32 = (
    0, 1, 2, 0x7F, 0x80, 0xFF, 0x100, 0xFFFF, 0x10000, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF,
    0x3F800000, 0x7F800000, 0xFF800000, 0x7FC00000, 0x7FA00000, 88, 72, 16, 5192, 59 * 88,
    60 * 88, 354, 180, 186, 360,
)
INTERESTING_U8 = (0, 1, 2, 0x7F, 0x80, 0xFE, 0xFF)


def _try_import(name: str):
    try:
        return importlib.import_module(f"mocapstream.codecs.{name}")
    except ImportError:
        return None


# --- seeds: valid packets written from the specification ----------------------------------


def _record(rng: np.random.Generator) -> np.ndarray:
    f = empty_frames(1)
    for name in FLOAT_FIELDS:
        f[name] = rng.standard_normal(f[name].shape).astype(np.float32)
    f["lost"] = rng.integers(0, 2, (1, 59))
    f["frame"] = int(rng.integers(0, 2**32))
    f["avatar"] = int(rng.integers(0, 8))
    return f


def _bvh_header_legacy(count: int, disp: int, ref: int, avatar: int = 0) -> bytes:
    return (
        b"\xff\xdd" + bytes([0, 0, 0, 1]) + struct.pack("<IIII", count, disp, ref, avatar)
        + b"legacy".ljust(32, b"\0") + bytes(8) + b"\xff\xee"
    )


def _bvh_header_studio(count: int, disp: int, ref: int, version=(1, 1, 0, 1), flags=0,
                       frame=0, timecode=0) -> bytes:
    major, minor, revision, build = version
    return (
        b"\xff\xdd" + bytes([build, revision, minor, major]) + struct.pack("<H", count)
        + bytes([disp, ref]) + struct.pack("<I", 1) + b"studio".ljust(32, b"\0")
        + struct.pack("<I", frame) + bytes(4) + struct.pack("<I", timecode)
        + struct.pack("<I", flags) + b"\xff\xee"
    )


def _bvh_trailer(n_bodies: int, grounding: bool) -> bytes:
    t = struct.pack("<I", n_bodies)
    for i in range(n_bodies):
        t += struct.pack("<iIIi3f4f", i, 0, 0, 1, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0)
    if grounding:
        t += struct.pack("<I", 1) + struct.pack("<II30f", 3, 0, *([0.5] * 30))
        t += struct.pack("<I", 2) + struct.pack("<II", 3, 6)
    return t


def build_seeds(seed: int = 0) -> dict[str, list[bytes]]:
    """Valid packets per family (calc, calc-legacy, and bvh / bvh-string when importable)."""
    rng = np.random.default_rng(seed)
    seeds: dict[str, list[bytes]] = {"calc": [], "calc-legacy": []}
    for _ in range(3):
        f = _record(rng)
        seeds["calc"].append(calc.encode(f))
        seeds["calc"].append(calc.encode(f, lost_as="f32"))
        for mask in (0x01, 0x21, 0x7E, 0x81, 0xFE):
            seeds["calc"].append(calc.encode(f, field_mask=mask, n_segments=int(rng.integers(1,
                                                                                          60))))
        ex = np.zeros(1, calc.PNL_EXTRAS_DTYPE)[0]
        ex["compass"] = 0.5
        ex["temperature"] = 30.0
        for mask in (0x3FF, 0x1FF, 0x2FF, 0x0FF, 0x3F, 0x08):
            seeds["calc"].append(calc.encode(f, device="pnl", field_mask=mask, extras=ex,
                                             n_segments=int(rng.integers(1, 60))))
        seeds["calc"].append(seeds["calc"][-1] + seeds["calc"][0])  # two frames back to back
        seeds["calc-legacy"].append(calc_legacy.encode(f))
        seeds["calc-legacy"].append(calc_legacy.encode(f, n_segments=21))
        seeds["calc-legacy"].append(calc_legacy.encode(f, n_segments=1) * 3)
    c = seeds["command"] = []
    for name, extra in command.COMMANDS.items():
        fields = {k: "Hibernate" if k == "ExtraFlag" else "x" for k in extra}
        c.append(command.encode_message(command.Command(name, int(rng.integers(0, 2**32)),
                                                        float(rng.standard_normal()), fields)))
    c.append(command.encode_message(command.Result("StartRecored", 5, 0, "ok", 1.5)))
    c.append(command.encode_message(command.Response("StartRecored", 5)))
    c.append(command.encode_message(command.Notify("RecordStarted", {"TakeName": "t"})))
    c.append(seeds["calc"][0] + c[0] + seeds["calc"][1] + c[-1])  # interleaved with data
    if _try_import("bvh") is not None:
        b = seeds["bvh"] = []
        for disp, ref in ((1, 0), (0, 0), (1, 1), (0, 1)):
            count = (354 if disp else 180) + (6 if ref else 0)
            payload = rng.standard_normal(count).astype("<f4").tobytes()
            b.append(_bvh_header_legacy(count, disp, ref) + payload)
            b.append(_bvh_header_studio(count, disp, ref) + payload)
            b.append(_bvh_header_studio(count, disp, ref, version=(2, 0, 0, 0)) + payload
                     + _bvh_trailer(0, False))
            b.append(_bvh_header_studio(count, disp, ref, version=(2, 1, 0, 4),
                                        flags=(1 << 30) | (1 << 31), timecode=0x12345)
                     + payload + _bvh_trailer(2, True))
        b.append(b[1] + b[2])
    if _try_import("bvh_string") is not None:
        s = seeds["bvh-string"] = []
        for count in (180, 354, 186):
            vals = " ".join(f"{v:.6f}" for v in rng.standard_normal(count))
            s.append(f"0 Alice {vals} ||".encode())
            s.append(f"3 {vals}||".encode())
        s.append(s[0] + s[1])
    return seeds


# --- mutation ------------------------------------------------------------------------------


class Mutator:
    """Random packets: mutations of valid seeds (most) and plain random bytes."""

    def __init__(self, seeds: dict[str, list[bytes]], rng: random.Random) -> None:
        self.rng = rng
        self.families = [family for family in seeds.values() if family]
        self.pool = [p for family in self.families for p in family]
        self.tokens = [b"\xcf\xdc", b"\xcf\xec", b"\xff\x88", b"\xff\x99", b"\xff\xdd",
                       b"\xff\xee", b"||", b"CCCC"]

    def packet(self) -> bytes:
        r = self.rng
        k = r.random()
        if k < 0.08:
            return r.randbytes(r.randrange(0, 400))
        if k < 0.12:  # random bytes framed by a real header's tokens
            p = bytearray(r.randbytes(r.randrange(64, 600)))
            start = r.choice(self.tokens[0::2])
            end = self.tokens[self.tokens.index(start) + 1]
            p[0:2], p[62:64] = start, end
            return bytes(p)
        p = bytearray(r.choice(r.choice(self.families)))
        for _ in range(1 + int(r.expovariate(0.7))):
            self._mutate(p)
        return bytes(p)

    def _mutate(self, p: bytearray) -> None:
        r = self.rng
        n = len(p)
        op = r.randrange(10)
        if n == 0:
            p += r.randbytes(r.randrange(1, 80))
        elif op == 0:  # flip bits
            for _ in range(r.randrange(1, 9)):
                i = r.randrange(n)
                p[i] ^= 1 << r.randrange(8)
        elif op == 1:  # interesting byte
            p[r.randrange(n)] = r.choice(INTERESTING_U8)
        elif op in (2, 3):  # interesting u32, mostly in the header
            hi = min(n, 64) if op == 2 else n
            if hi >= 4:
                i = r.randrange(0, hi - 3)
                p[i:i + 4] = struct.pack("<I", r.choice(INTERESTING_U32))
        elif op == 4:  # u16 field (mask, DataCount of 1.1 BVH)
            if n >= 2:
                i = r.choice((6, 54, 8, 50)) if n > 56 and r.random() < 0.7 else r.randrange(n - 1)
                p[i:i + 2] = struct.pack("<H", r.randrange(0x10000))
        elif op == 5:  # truncate
            del p[r.randrange(n):]
        elif op == 6:  # extend
            p += r.randbytes(r.randrange(1, 200))
        elif op == 7:  # duplicate or delete a slice
            i = r.randrange(n)
            j = min(n, i + r.randrange(1, 128))
            if r.random() < 0.5:
                p[i:i] = p[i:j]
            else:
                del p[i:j]
        elif op == 8:  # splice another seed
            other = r.choice(self.pool)
            i = r.randrange(n)
            p[i:] = other[r.randrange(len(other)):]
        else:  # insert a token
            i = r.randrange(n)
            p[i:i] = r.choice(self.tokens)


# --- decoders under test ---------------------------------------------------------------------


def _decoders() -> list[tuple[str, Callable[[bytes], object]]]:
    out_calc = np.zeros(64, FRAME_DTYPE)

    def calc_into(data: bytes):
        return calc.decode_into(data, out_calc[: len(data) // 64 + 1])

    def legacy_into(data: bytes):
        return calc_legacy.decode_into(data, out_calc[: len(data) // 64 + 1])

    decs: list[tuple[str, Callable[[bytes], object]]] = [
        ("calc.decode", calc.decode),
        ("calc.decode(allow_nonfinite)", lambda d: calc.decode(d, allow_nonfinite=True)),
        ("calc.decode_into", calc_into),
        ("calc.decode_pnl", calc.decode_pnl),
        ("calc.parse_header", calc.parse_header),
        ("calc.frame_length", calc.frame_length),
        ("calc_legacy.decode", calc_legacy.decode),
        ("calc_legacy.decode_into", legacy_into),
        ("calc_legacy.parse_header", calc_legacy.parse_header),
        ("calc_legacy.frame_length", calc_legacy.frame_length),
        ("command.decode", command.decode),
        ("command.decode_message", command.decode_message),
        ("command.frame_length", command.frame_length),
    ]
    bvh = _try_import("bvh")
    if bvh is not None:
        decs += [
            ("bvh.decode", bvh.decode),
            ("bvh.decode(ZYX, legacy)", lambda d: bvh.decode(d, "ZYX", "legacy")),
            ("bvh.frame_length", bvh.frame_length),
            ("bvh.parse_header", bvh.parse_header),
        ]
        if hasattr(bvh, "decode_into") and hasattr(bvh, "POSE_DTYPE"):
            out_pose = np.zeros(64, bvh.POSE_DTYPE)
            decs.append(("bvh.decode_into",
                         lambda d: bvh.decode_into(d, out_pose[: len(d) // 64 + 1])))
    bvh_string = _try_import("bvh_string")
    if bvh_string is not None:
        decs.append(("bvh_string.decode", bvh_string.decode))
    # the registry's uniform entry points, every format
    decs += [(f"FORMATS[{name!r}].decode_named", codec.decode_named)
             for name, codec in FORMATS.items()]
    return decs


#: Every registered format gets a framer (bvh-legacy shares bvh's framing; it is cheap).
FRAMER_FORMATS = tuple(FORMATS)


@dataclass
class FuzzReport:
    packets: int = 0
    seconds: float = 0.0
    ok: Counter = field(default_factory=Counter)
    errors: Counter = field(default_factory=Counter)  # (decoder, kind) -> count
    fed: Counter = field(default_factory=Counter)  # decoder -> packets fed
    failures: list[tuple[str, str, bytes]] = field(default_factory=list)
    warnings: Counter = field(default_factory=Counter)  # (decoder, warning text) -> count
    framer_frames: Counter = field(default_factory=Counter)

    def summary(self) -> str:
        lines = [f"{self.packets} packets in {self.seconds:.1f} s "
                 f"({self.packets / max(self.seconds, 1e-9):,.0f}/s)"]
        for name in self.fed:
            errs = sum(v for (d, _), v in self.errors.items() if d == name)
            lines.append(f"  {name:32s} fed {self.fed[name]:>8}  ok {self.ok[name]:>8}  "
                         f"typed errors {errs:>8}")
        for name, n in self.framer_frames.items():
            lines.append(f"  framer {name:25s} frames {n:>8}")
        for (dec, text), n in self.warnings.items():
            lines.append(f"  warning x{n} from {dec}: {text}")
        lines.append(f"  failures: {len(self.failures)}")
        for dec, err, data in self.failures[:10]:
            lines.append(f"    {dec}: {err}\n      packet {data[:96].hex()}... ({len(data)} B)")
        return "\n".join(lines)


def run(*, packets: int | None = None, seconds: float | None = None, seed: int = 0,
        max_failures: int = 50) -> FuzzReport:
    """Fuzz until ``packets`` were made or ``seconds`` passed (whichever is given)."""
    if packets is None and seconds is None:
        packets = 100_000
    rng = random.Random(seed)
    seeds = build_seeds(seed)
    mut = Mutator(seeds, rng)
    decs = _decoders()
    framers = {}
    for name in FRAMER_FORMATS:
        try:
            framers[name] = Framer(name, max_buffer=1 << 16)
        except ImportError:
            pass
    frame_checks = {"calc": calc.decode, "calc-legacy": calc_legacy.decode}
    rep = FuzzReport()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _loop(rep, mut, decs, framers, frame_checks, rng, packets, seconds, max_failures,
              caught)
    return rep


def _loop(rep, mut, decs, framers, frame_checks, rng, packets, seconds, max_failures, caught):
    t0 = time.perf_counter()
    stream: list[bytes] = []
    while True:
        if packets is not None and rep.packets >= packets:
            break
        if seconds is not None and rep.packets % 256 == 0 and time.perf_counter() - t0 >= seconds:
            break
        data = mut.packet()
        rep.packets += 1
        for name, fn in decs:
            rep.fed[name] += 1
            try:
                fn(data)
            except DecodeError as e:
                rep.errors[(name, e.kind)] += 1
            except Exception as e:  # the finding: anything but a typed decode error
                if len(rep.failures) < max_failures:
                    rep.failures.append((name, f"{type(e).__name__}: {e}", data))
            else:
                rep.ok[name] += 1
            if caught:  # a warning is not a failure, but it is reported
                for w in caught:
                    rep.warnings[(name, f"{w.category.__name__}: {w.message}")] += 1
                caught.clear()
        stream.append(data)
        if len(stream) == 64:
            _feed_framers(framers, b"".join(stream), rng, rep, frame_checks, max_failures)
            stream.clear()
    rep.seconds = time.perf_counter() - t0


def _feed_framers(framers, blob: bytes, rng: random.Random, rep: FuzzReport, checks,
                  max_failures: int) -> None:
    for name, fr in framers.items():
        pos = 0
        while pos < len(blob):
            step = rng.choice((1, 7, 64, 500, 4096, 70000))
            chunk = blob[pos:pos + step]
            pos += step
            try:
                frames = fr.feed(chunk)
            except Exception as e:
                if len(rep.failures) < max_failures:
                    rep.failures.append((f"Framer({name})", f"{type(e).__name__}: {e}", chunk))
                continue
            if fr.buffered > fr.max_buffer and len(rep.failures) < max_failures:
                rep.failures.append((f"Framer({name})", f"holds {fr.buffered} bytes", b""))
            rep.framer_frames[name] += len(frames)
            for c in fr.take_commands():  # whole command frames: their JSON may still be bad
                rep.framer_frames[f"{name} commands"] += 1
                try:
                    command.decode_message(c)
                except DecodeError:
                    pass
                except Exception as e:
                    if len(rep.failures) < max_failures:
                        rep.failures.append((f"Framer({name})->command",
                                             f"{type(e).__name__}: {e}", c))
            check = checks.get(name)
            for f in frames:
                if check is None:
                    continue
                try:
                    check(f)
                except DecodeError:
                    pass
                except Exception as e:
                    if len(rep.failures) < max_failures:
                        rep.failures.append((f"Framer({name})->decode",
                                             f"{type(e).__name__}: {e}", f))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=None, help="run this long")
    ap.add_argument("--packets", type=int, default=None, help="or this many packets")
    ap.add_argument("--seed", type=int, default=None, help="random seed (default: from time)")
    args = ap.parse_args(argv)
    seed = args.seed if args.seed is not None else int(time.time())
    if args.seconds is None and args.packets is None:
        args.seconds = 30.0
    print(f"seed {seed}")
    rep = run(packets=args.packets, seconds=args.seconds, seed=seed)
    print(rep.summary())
    return 1 if rep.failures else 0


if __name__ == "__main__":
    sys.exit(main())

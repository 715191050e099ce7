"""Decode and encode rates per wire format, next to a plain ``struct`` codec of the same bytes.

    python tools/bench_codecs.py            # about 20-40 s
    python tools/bench_codecs.py --time 0.2 # quicker, noisier

Each figure is the best of ``--repeat`` runs of about ``--time`` seconds. The baseline is
measured in the same run on the same bytes: ``struct.unpack_from`` of the header and the whole
payload in one call (a tuple of Python numbers: less than a record), and ``struct.pack`` of a
prepared tuple for encoding. Machines here are noisy: compare the ratios, not absolute times.
Goal (issue 3): full PNS Calc decode >= 200,000 frames/s on one core (about 5 us a frame).
"""

from __future__ import annotations

import argparse
import importlib
import struct
import time
from collections.abc import Callable

import numpy as np

from mocapstream.codecs import calc, calc_batch, calc_legacy
from mocapstream.record import FLOAT_FIELDS, FRAME_DTYPE, empty_frames

BATCH = 256  # frames per encode_batch call (rates are per frame)


def rate(fn: Callable[[], object], seconds: float, repeat: int) -> float:
    """Calls per second, best of ``repeat`` runs of about ``seconds`` each."""
    n = 1
    while True:  # calibrate
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        dt = time.perf_counter() - t0
        if dt > 0.05:
            break
        n *= 4
    n = max(1, int(n * seconds / dt))
    best = 0.0
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = max(best, n / (time.perf_counter() - t0))
    return best


def record(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    f = empty_frames(1)
    for name in FLOAT_FIELDS:
        f[name] = rng.standard_normal(f[name].shape).astype(np.float32)
    f["lost"] = rng.integers(0, 2, (1, 59))
    f["frame"], f["avatar"] = 1000, 1
    return f


def struct_codec(data: bytes, payload_fmt: str, header_fmt: str):
    """A plain struct decoder/encoder of these bytes: the baseline."""
    header = struct.Struct(header_fmt)
    payload = struct.Struct(payload_fmt)
    assert header.size + payload.size == len(data), (header.size, payload.size, len(data))
    values = header.unpack_from(data, 0), payload.unpack_from(data, header.size)

    def dec():
        return header.unpack_from(data, 0), payload.unpack_from(data, header.size)

    def enc():
        return header.pack(*values[0]) + payload.pack(*values[1])

    assert enc() == data
    return dec, enc


def cases() -> list[dict]:
    f = record()
    out = np.zeros(1, FRAME_DTYPE)
    rows = []

    pns = calc.encode(f)
    batch = np.repeat(f, BATCH)
    # The receiver's path for full PNS frames: a receive batch staged, decoded at once.
    staged = calc_batch.CalcBatch(BATCH)
    for _ in range(BATCH):
        staged.add(pns, 1, 1000, 0, 0)
    outs = np.zeros(BATCH, FRAME_DTYPE)
    words = outs.view(np.uint32).reshape(BATCH, -1)
    float_words = words[:, calc_batch.FLOAT0 : calc_batch.FLOAT0 + calc_batch.N_FLOAT]
    lost_view = outs["lost"]

    def decode_batch():
        calc_batch.decode_rows(staged.payload(), float_words, lost_view)
        outs["frame"] = staged.frames
        outs["avatar"] = staged.avatars

    dec_b, enc_b = struct_codec(pns, "<" + "I20fI" * 59, "<H4BII32sIIHHIH")
    rows.append(dict(
        name="calc PNS full (5256 B)",
        decode=lambda: calc.decode(pns),
        decode_into=lambda: calc.decode_into(pns, out),
        decode_batch=decode_batch,
        encode=lambda: calc.encode(f),
        encode_batch=lambda: calc.encode_batch(batch),
        base_dec=dec_b, base_enc=enc_b,
    ))
    ex = np.zeros(1, calc.PNL_EXTRAS_DTYPE)[0]
    ex["compass"], ex["temperature"] = 0.5, 30.0
    pnl = calc.encode(f, device="pnl", field_mask=0x1FF, extras=ex)
    dec_b, enc_b = struct_codec(pnl, "<" + "III10f3ffI" * 59, "<H4BII32sIIHHIH")
    rows.append(dict(
        name=f"calc PNL full ({len(pnl)} B)",
        decode=lambda: calc.decode(pnl),
        decode_into=lambda: calc.decode_into(pnl, out),
        decode_extras=lambda: calc.decode_pnl(pnl),
        encode=lambda: calc.encode(f, device="pnl", field_mask=0x1FF, extras=ex),
        base_dec=dec_b, base_enc=enc_b,
    ))
    leg = calc_legacy.encode(f)
    dec_b, enc_b = struct_codec(leg, "<" + "16f" * 59, "<H4BII32sIIIIH")
    rows.append(dict(
        name=f"calc-legacy 59 seg ({len(leg)} B)",
        decode=lambda: calc_legacy.decode(leg),
        decode_into=lambda: calc_legacy.decode_into(leg, out),
        encode=lambda: calc_legacy.encode(f),
        base_dec=dec_b, base_enc=enc_b,
    ))
    try:
        bvh = importlib.import_module("mocapstream.codecs.bvh")
        convert = importlib.import_module("mocapstream.codecs.bvh_convert")
    except ImportError:
        bvh = None
    if bvh is not None:
        pose = convert.frames_to_poses(f)[0]
        frame = bvh.encode(pose)
        dec_b, enc_b = struct_codec(frame, "<354f", "<H4BHBBI32sIIII H".replace(" ", ""))
        row = dict(
            name=f"bvh 1.1 WithDisp ({len(frame)} B)",
            decode=lambda: bvh.decode(frame),
            encode=lambda: bvh.encode(pose),
            base_dec=dec_b, base_enc=enc_b,
        )
        if hasattr(bvh, "decode_into") and hasattr(bvh, "POSE_DTYPE"):
            pout = np.zeros(1, bvh.POSE_DTYPE)
            row["decode_into"] = lambda: bvh.decode_into(frame, pout)
        rows.append(row)
        try:
            bvh_string = importlib.import_module("mocapstream.codecs.bvh_string")
        except ImportError:
            bvh_string = None
        if bvh_string is not None:
            text = bvh_string.encode(pose)
            values = bvh.payload_values(pose, with_disp=True, with_reference=False).tolist()

            def base_text_dec():
                parts = text.split()
                return int(parts[0]), [float(x) for x in parts[1:-1]]

            def base_text_enc():
                return ("1 " + " ".join(map(repr, values)) + " ||").encode()

            rows.append(dict(
                name=f"bvh-string ({len(text)} B)",
                decode=lambda: bvh_string.decode(text),
                encode=lambda: bvh_string.encode(pose),
                base_dec=base_text_dec, base_enc=base_text_enc,
                base_note="split + float()",
            ))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--time", type=float, default=0.5, help="seconds per measurement run")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    print(f"numpy {np.__version__}; best of {args.repeat} x ~{args.time}s; frames/s "
          "(us/frame); ratio = ours / plain struct of the same bytes, same run\n")
    head = f"{'format':32s} {'op':14s} {'ours':>22s} {'struct baseline':>22s} {'ratio':>7s}"
    print(head)
    print("-" * len(head))
    for row in cases():
        base = {"decode": rate(row["base_dec"], args.time, args.repeat),
                "encode": rate(row["base_enc"], args.time, args.repeat)}
        for op in ("decode", "decode_into", "decode_batch", "decode_extras", "encode",
                   "encode_batch"):
            if op not in row:
                continue
            per_call = BATCH if op.endswith("_batch") else 1
            r = rate(row[op], args.time, args.repeat) * per_call
            b = base["encode" if op.startswith("encode") else "decode"]
            print(f"{row['name']:32s} {op:14s} {r:>12,.0f} ({1e6 / r:6.2f} us) "
                  f"{b:>12,.0f} ({1e6 / b:6.2f} us) {r / b:>6.2f}x")
    print(f"\ndecode_batch / encode_batch: {BATCH} frames a call (the receiver's and the replay "
          "server's paths); rates per frame")
    print("goal: calc PNS full decode >= 200,000 frames/s (5 us a frame)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

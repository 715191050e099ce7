"""Axis Neuron's older Calc (0x88FF / 0x99FF): golden vectors by hand from docs/PROTOCOL.md
(section calc-legacy), the documented mapping, bad input, round trips."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream.codecs import calc_legacy
from mocapstream.codecs.errors import (
    BadDataCount,
    BadEndToken,
    BadStartToken,
    DecodeError,
    NonFiniteValue,
    TooManySegments,
    TooShort,
)
from mocapstream.record import FLOAT_FIELDS, FRAME_DTYPE, LOST_UNKNOWN, empty_frames


def header(count_floats: int, *, version=(1, 0, 0, 0), avatar=0, name=b"", frame=0,
           reserved=(0, 0, 0), start=0x88FF, end=0x99FF) -> bytes:
    major, minor, revision, build = version
    h = (
        struct.pack("<H", start)
        + bytes([build, revision, minor, major])
        + struct.pack("<I", count_floats)
        + struct.pack("<I", avatar)
        + name.ljust(32, b"\0")
        + struct.pack("<I", frame)
        + struct.pack("<3I", *reserved)
        + struct.pack("<H", end)
    )
    assert len(h) == 64
    return h


def segment(k: int) -> bytes:
    """position, velocity, quaternion w x y z, acceleration, gyro: 16 floats."""
    return struct.pack(
        "<16f",
        10.0 + k, 20.0 + k, 30.0 + k,  # position
        0.5, -0.5, k / 4,  # velocity
        0.75, 0.25, -0.25, k / 64,  # quaternion, w first
        1.0, 2.0, 9.75,  # acceleration
        -k / 8, 0.0, 0.125,  # gyro
    )


def golden(n: int = 21, **kw) -> bytes:
    return header(16 * n, **kw) + b"".join(segment(k) for k in range(n))


def test_literal_one_segment():
    data = bytes.fromhex(
        "ff88" "00000001" "10000000" "02000000" + "4e" + "00" * 31 + "07000000"
        + "00000000" * 3 + "ff99"
        + "0000803f" "00000040" "00004040"  # position 1, 2, 3
        + "00000000" * 3  # velocity
        + "0000803f" "00000000" "00000000" "00000000"  # quaternion w=1
        + "00000000" * 6
    )
    h = calc_legacy.parse_header(data)
    assert h == calc_legacy.LegacyCalcHeader(
        version=(1, 0, 0, 0), data_count=16, avatar_index=2, avatar_name="N", frame_index=7,
        reserved=(0, 0, 0), n_segments=1)
    rec = calc_legacy.decode(data)[0]
    assert rec["joint_posi"][0].tolist() == [1.0, 2.0, 3.0]
    assert rec["bone_quat"][0].tolist() == [0.0, 0.0, 0.0, 1.0]  # x, y, z, w
    assert calc_legacy.frame_length(data) == len(data) == 128


def test_golden_mapping():
    data = golden(21, avatar=4, name=b"Neuron", frame=99, reserved=(1, 2, 3))
    rec = calc_legacy.decode(data)
    assert rec.dtype == FRAME_DTYPE and rec.shape == (1,)
    r = rec[0]
    assert (r["frame"], r["avatar"]) == (99, 4)
    assert (r["lost"] == LOST_UNKNOWN).all()
    assert np.isnan(r["sensor_quat"]).all()
    for k in range(21):
        assert r["joint_posi"][k].tolist() == [10.0 + k, 20.0 + k, 30.0 + k]
        assert r["joint_velo"][k].tolist() == [0.5, -0.5, k / 4]
        assert r["bone_quat"][k].tolist() == [0.25, -0.25, k / 64, 0.75]
        assert r["sensor_acce"][k].tolist() == [1.0, 2.0, 9.75]
        assert r["sensor_gyro"][k].tolist() == [-k / 8, 0.0, 0.125]
    for name in FLOAT_FIELDS:
        assert np.isnan(r[name][21:]).all()
    assert calc_legacy.parse_header(data).reserved == (1, 2, 3)
    # The encoder writes these bytes back (reserved words as 0).
    assert calc_legacy.encode(rec, n_segments=21, avatar_name="Neuron") == golden(
        21, avatar=4, name=b"Neuron", frame=99)


def test_several_frames_and_decode_into():
    data = golden(3, frame=1) + golden(59, frame=2)
    out = empty_frames(4)
    assert calc_legacy.decode_into(data, out[1:], recv_mono_ns=5, recv_wall_ns=6) == 2
    assert out["frame"][1:3].tolist() == [1, 2]
    assert out["recv_mono_ns"][1:3].tolist() == [5, 5]
    assert np.isnan(out["joint_posi"][1, 3:]).all() and not np.isnan(out["joint_posi"][2]).any()
    assert out[1:3].tobytes() != calc_legacy.decode(data).tobytes()  # stamps differ
    ref = calc_legacy.decode(data)
    ref["recv_mono_ns"], ref["recv_wall_ns"] = 5, 6
    assert out[1:3].tobytes() == ref.tobytes()


def _with(data: bytes, offset: int, raw: bytes) -> bytes:
    b = bytearray(data)
    b[offset:offset + len(raw)] = raw
    return bytes(b)


GOOD = golden(2)

BAD = [
    (GOOD[:40], TooShort, "calc-legacy: 40 bytes, a header needs 64"),
    (_with(GOOD, 0, b"\xcf\xdc"), BadStartToken,
     "calc-legacy: start token CF DC, expected FF 88"),
    (_with(GOOD, 62, b"\xff\xee"), BadEndToken,
     "calc-legacy: end token FF EE at +62, expected FF 99"),
    (_with(GOOD, 6, struct.pack("<I", 33)), BadDataCount,
     "calc-legacy: DataCount 33 is not a whole number of 16-float segments"),
    (_with(GOOD, 6, struct.pack("<I", 0)), BadDataCount, "calc-legacy: DataCount 0 (no segments)"),
    (_with(GOOD, 6, struct.pack("<I", 60 * 16)), TooManySegments,
     "calc-legacy: 60 segments, at most 59"),
    (_with(GOOD, 6, struct.pack("<I", 48)), BadDataCount,
     "calc-legacy: DataCount 48 needs 256 bytes, the packet holds 192"),
    (GOOD + b"\x01\x02\x03", BadDataCount,
     "calc-legacy: DataCount 32 leaves 3 trailing bytes that are not a frame (195 bytes held)"),
    (_with(GOOD, 64 + 64 + 4 * 7, struct.pack("<f", float("nan"))), NonFiniteValue,
     "calc-legacy: segment 1 (RightUpLeg): quaternion is not finite"),
    (_with(GOOD, 64 + 4 * 15, struct.pack("<f", float("inf"))), NonFiniteValue,
     "calc-legacy: segment 0 (Hips): gyro is not finite"),
]


@pytest.mark.parametrize(("data", "exc", "message"), BAD)
def test_bad_input(data, exc, message):
    with pytest.raises(exc) as info:
        calc_legacy.decode(data)
    assert str(info.value) == message and isinstance(info.value, DecodeError)
    with pytest.raises(exc):
        calc_legacy.decode_into(data, empty_frames(3))


def test_nonfinite_allowed_and_frame_length():
    bad = _with(GOOD, 64, struct.pack("<f", float("nan")))
    assert np.isnan(calc_legacy.decode(bad, allow_nonfinite=True)["joint_posi"][0, 0, 0])
    assert calc_legacy.frame_length(GOOD[:10]) is None
    with pytest.raises(BadStartToken):
        calc_legacy.frame_length(b"\x00\x00")
    assert calc_legacy.frame_length(GOOD[:64]) == len(GOOD)


def test_encode_refuses_nonfinite():
    f = calc_legacy.decode(golden(59))
    f["sensor_gyro"][0, 3, 2] = np.inf
    with pytest.raises(ValueError, match="segment 3: sensor_gyro is not finite"):
        calc_legacy.encode(f)
    calc_legacy.encode(f, allow_nonfinite=True)
    g = empty_frames(1)  # sensor_quat and Lost are not written, so NaN there is fine
    for name in FLOAT_FIELDS[1:]:
        g[name] = 0.0
    assert len(calc_legacy.encode(g)) == 64 + 59 * 64


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 59), frame=st.integers(0, 2**32 - 1),
       avatar=st.integers(0, 2**32 - 1),
       # Encodable names only (no lone surrogates), short enough not to be cut at 32 bytes.
       name=st.text(st.characters(exclude_categories=("Cs",), exclude_characters="\0"),
                    max_size=10).filter(lambda s: len(s.encode()) <= 32))
def test_roundtrip(seed, n, frame, avatar, name):
    rng = np.random.default_rng(seed)
    f = empty_frames(1)
    for field in FLOAT_FIELDS:
        f[field] = rng.standard_normal(f[field].shape).astype(np.float32)
    f["frame"], f["avatar"] = frame, avatar
    data = calc_legacy.encode(f, n_segments=n, avatar_name=name)
    assert calc_legacy.parse_header(data).avatar_name == name
    got = calc_legacy.decode(data)[0]
    assert (got["frame"], got["avatar"]) == (frame, avatar)
    for field in ("joint_posi", "joint_velo", "bone_quat", "sensor_acce", "sensor_gyro"):
        np.testing.assert_array_equal(got[field][:n], f[field][0, :n])
        assert np.isnan(got[field][n:]).all()
    assert np.isnan(got["sensor_quat"]).all() and (got["lost"] == LOST_UNKNOWN).all()


def zero_frame():
    f = empty_frames(1)
    for field in FLOAT_FIELDS:
        f[field] = 0.0
    return f


def test_encode_rejects_a_name_without_utf8_form():
    with pytest.raises(ValueError, match=r"calc-legacy encode: avatar name .* cannot be encoded "
                       r"as UTF-8") as info:
        calc_legacy.encode(zero_frame(), n_segments=1, avatar_name="\ud800")
    assert type(info.value) is ValueError

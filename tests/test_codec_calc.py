"""Axis Studio Calc codec: golden vectors built by hand from docs/PROTOCOL.md (section calc) with
struct.pack, never by our encoder; round trips with hypothesis; every bad input by type and
message."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream.codecs import bvh, calc
from mocapstream.codecs.errors import (
    BadDataCount,
    BadEndToken,
    BadFieldMask,
    BadLostWord,
    BadStartToken,
    DecodeError,
    NonFiniteValue,
    TooManySegments,
    TooShort,
    UnknownDeviceType,
    UnknownVersion,
)
from mocapstream.record import FLOAT_FIELDS, FRAME_DTYPE, LOST_UNKNOWN, concat, empty_frames
from mocapstream.skeleton import LEGACY

F32_ONE = 0x3F800000


def header(
    count: int,
    *,
    version=(2, 0, 1, 0),
    avatar=0,
    name=b"",
    frame=0,
    device=1,
    mask=0xFF,
    ignored56=0,
    word58=0,
    start=0xDCCF,
    end=0xECCF,
) -> bytes:
    """The 64-byte header exactly as the spec's table lays it out, field by field."""
    major, minor, revision, build = version
    h = (
        struct.pack("<H", start)
        + bytes([build, revision, minor, major])
        + struct.pack("<I", count)
        + struct.pack("<I", avatar)
        + name.ljust(32, b"\0")
        + struct.pack("<I", frame)
        + struct.pack("<I", device)
        + struct.pack("<H", mask)
        + struct.pack("<H", ignored56)
        + struct.pack("<I", word58)
        + struct.pack("<H", end)
    )
    assert len(h) == 64
    return h


def seg_values(k: int) -> dict[str, tuple[float, ...]]:
    """Distinct, exactly representable values per segment and field."""
    return {
        "sensor_quat": (k + 0.125, k + 0.25, k + 0.375, k + 0.5),
        "sensor_gyro": (-k - 0.5, -k - 0.75, -k - 1.0),
        "sensor_acce": (k * 2.0, k * 2.0 + 1, k * 2.0 + 2),
        "joint_velo": (k / 8, k / 16, k / 32),
        "joint_posi": (100.0 + k, 200.0 + k, 300.0 + k),
        "bone_quat": (0.5, -0.5, k / 64, 1 - k / 64),
    }


def pns_block(k: int, lost_word: int, tail: int = 0) -> bytes:
    v = seg_values(k)
    return (
        struct.pack("<I", lost_word)
        + struct.pack("<4f", *v["sensor_quat"])
        + struct.pack("<3f", *v["sensor_gyro"])
        + struct.pack("<3f", *v["sensor_acce"])
        + struct.pack("<3f", *v["joint_velo"])
        + struct.pack("<3f", *v["joint_posi"])
        + struct.pack("<4f", *v["bone_quat"])
        + struct.pack("<I", tail)
    )


def full_pns_golden(lost_words=None, tail=0, **kw) -> bytes:
    lost_words = [k % 2 for k in range(59)] if lost_words is None else lost_words
    payload = b"".join(pns_block(k, lost_words[k], tail) for k in range(59))
    assert len(payload) == 5192
    return header(5192, **kw) + payload


# --- golden vectors ---------------------------------------------------------------------


def test_literal_minimal_frame():
    # One block, mask 0x0002 (sensor quaternion only), written out byte by byte.
    data = bytes.fromhex(
        "cfdc" "00010002" "10000000" "03000000" + "41" + "00" * 31 + "2a000000" "01000000"
        "0200" "0000" "00000000" "cfec"
        "00000000" "00000000" "00000000" "0000803f"
    )
    assert len(data) == 80
    h = calc.parse_header(data)
    assert h == calc.CalcHeader(
        version=(2, 0, 1, 0), data_count=16, avatar_index=3, avatar_name="A", frame_index=42,
        device_type=1, field_mask=2, block_size=16, n_segments=1,
    )
    rec = calc.decode(data)
    assert rec.shape == (1,) and rec.dtype == FRAME_DTYPE
    assert rec["frame"][0] == 42 and rec["avatar"][0] == 3
    assert rec["sensor_quat"][0, 0].tolist() == [0.0, 0.0, 0.0, 1.0]
    assert np.isnan(rec["sensor_quat"][0, 1:]).all()
    for name in FLOAT_FIELDS[1:]:
        assert np.isnan(rec[name]).all()
    assert (rec["lost"] == LOST_UNKNOWN).all()
    assert rec["recv_mono_ns"][0] == 0 and rec["recv_wall_ns"][0] == 0
    assert calc.frame_length(data) == 80


def test_golden_full_pns():
    data = full_pns_golden(avatar=5, name=b"Performer", frame=123456, tail=0xDEADBEEF,
                           ignored56=0xFFFF, word58=0x12345678)
    assert len(data) == 5256
    h = calc.parse_header(data)
    assert (h.data_count, h.block_size, h.n_segments, h.avatar_name) == (5192, 88, 59,
                                                                         "Performer")
    rec = calc.decode(data)[0]
    assert rec["frame"] == 123456 and rec["avatar"] == 5
    assert rec["lost"].tolist() == [k % 2 for k in range(59)]
    for k in range(59):
        for name, values in seg_values(k).items():
            assert rec[name][k].tolist() == pytest.approx(values, abs=0), (k, name)


def test_encoder_writes_the_golden_bytes():
    golden = full_pns_golden(avatar=5, name=b"Performer", frame=123456)
    rec = calc.decode(golden)
    assert calc.encode(rec, avatar_name="Performer") == golden
    assert calc.encode(rec[0], avatar_name="Performer") == golden


def test_lost_as_float32_and_negative_zero():
    words = [F32_ONE if k % 3 == 0 else (0x80000000 if k % 3 == 1 else 0) for k in range(59)]
    rec = calc.decode(full_pns_golden(lost_words=words))[0]
    assert rec["lost"].tolist() == [1 if k % 3 == 0 else 0 for k in range(59)]
    enc = calc.encode(rec, lost_as="f32")
    w = np.frombuffer(enc, "<u4", offset=64).reshape(59, 22)[:, 0]
    assert w.tolist() == [F32_ONE if k % 3 == 0 else 0 for k in range(59)]


def test_golden_pns_partial_mask():
    # Bits 0 (Lost) and 5 (joint position): 16-byte blocks, 3 of them.
    mask = 0b0010_0001
    payload = b"".join(
        struct.pack("<I", 1 if k == 1 else 0) + struct.pack("<3f", *seg_values(k)["joint_posi"])
        for k in range(3)
    )
    data = header(48, mask=mask, frame=9) + payload
    h = calc.parse_header(data)
    assert (h.block_size, h.n_segments) == (16, 3)
    rec = calc.decode(data)[0]
    assert rec["lost"][:3].tolist() == [0, 1, 0]
    assert (rec["lost"][3:] == LOST_UNKNOWN).all()
    for k in range(3):
        assert rec["joint_posi"][k].tolist() == list(seg_values(k)["joint_posi"])
    assert np.isnan(rec["joint_posi"][3:]).all()
    for name in FLOAT_FIELDS:
        if name != "joint_posi":
            assert np.isnan(rec[name]).all(), name
    # The encoder writes exactly these bytes for this mask and block count.
    assert calc.encode(rec, field_mask=mask, n_segments=3) == data


def test_golden_pns_mask_without_lost_is_unknown():
    mask = 0b0100_0000  # bone quaternion only
    payload = b"".join(struct.pack("<4f", *seg_values(k)["bone_quat"]) for k in range(59))
    rec = calc.decode(header(59 * 16, mask=mask) + payload)[0]
    assert (rec["lost"] == LOST_UNKNOWN).all()
    assert rec["bone_quat"][58].tolist() == list(seg_values(58)["bone_quat"])


def pnl_block(k: int, *, time_word: int | None) -> bytes:
    v = seg_values(k)
    b = (
        struct.pack("<I", 0xA0 + k)  # bit 0: unread
        + struct.pack("<I", 1000 + k)  # bit 1: sensor id
        + struct.pack("<I", 0xB0 + k)  # bit 2: unread
        + struct.pack("<4f", *v["sensor_quat"])
        + struct.pack("<3f", *v["sensor_gyro"])
        + struct.pack("<3f", *v["sensor_acce"])
        + struct.pack("<3f", 0.25 * k, -0.25 * k, 1.5)  # compass
        + struct.pack("<f", 36.5 + k)  # temperature
    )
    if time_word is not None:
        b += struct.pack("<I", time_word)
    return b


def test_golden_pnl_full():
    tc = (12 << 22) | (34 << 16) | (56 << 10) | 7 | (3 << 27)
    payload = b"".join(pnl_block(k, time_word=tc + k) for k in range(17))
    assert len(payload) == 17 * 72
    data = header(17 * 72, device=2, mask=0x01FF, avatar=2, frame=77) + payload
    h = calc.parse_header(data)
    assert (h.device_type, h.block_size, h.n_segments) == (2, 72, 17)
    rec, ex = calc.decode_pnl(data)
    rec, ex = rec[0], ex[0]
    assert (rec["lost"] == LOST_UNKNOWN).all()
    for k in range(17):
        v = seg_values(k)
        for name in ("sensor_quat", "sensor_gyro", "sensor_acce"):
            assert rec[name][k].tolist() == list(v[name])
    for name in ("joint_velo", "joint_posi", "bone_quat"):
        assert np.isnan(rec[name]).all()
    assert np.isnan(rec["sensor_quat"][17:]).all()
    assert ex["sensor_id"][:17].tolist() == [1000 + k for k in range(17)]
    assert (ex["sensor_id"][17:] == 0).all()
    assert ex["compass"][3].tolist() == [0.75, -0.75, 1.5]
    assert ex["temperature"][2] == 38.5
    assert np.isnan(ex["temperature"][17:]).all()
    assert ex["time"][:17].tolist() == [tc + k for k in range(17)]
    assert ex["time_kind"] == calc.TIME_SMPTE
    assert ex["unread0"][1] == 0xA1 and ex["unread2"][1] == 0xB1
    assert (ex["frame"], ex["avatar"], ex["device"], ex["n_segments"]) == (77, 2, 2, 17)
    assert calc.decode_timecode(int(ex["time"][0])) == (12, 34, 56, 7, 3)
    # decode() gives the same records without the extras
    assert calc.decode(data).tobytes() == rec.tobytes()
    # The encoder reproduces the frame from the record and the extras.
    assert calc.encode(rec, device="pnl", extras=ex, n_segments=17) == data


def test_pnl_wall_time_and_old_version():
    wall = calc.encode_walltime(13, 45, 30, 999)
    assert calc.decode_walltime(wall) == (13, 45, 30, 999)
    payload = pnl_block(0, time_word=wall)
    _, ex = calc.decode_pnl(header(72, device=2, mask=0x02FF) + payload)
    assert ex["time_kind"][0] == calc.TIME_WALL and ex["time"][0, 0] == wall
    # Before 2.0.1.0 the word is still in the block (size follows the mask) but means nothing.
    _, ex = calc.decode_pnl(header(72, device=2, mask=0x02FF, version=(2, 0, 0, 1)) + payload)
    assert ex["time_kind"][0] == calc.TIME_NONE and ex["time"][0, 0] == wall
    # Both bits: one shared word.
    _, ex = calc.decode_pnl(header(72, device=2, mask=0x03FF) + payload)
    assert ex["time_kind"][0] == calc.TIME_BOTH


def test_pnl_without_time_word():
    payload = b"".join(pnl_block(k, time_word=None) for k in range(2))
    rec, ex = calc.decode_pnl(header(2 * 68, device=2, mask=0x00FF) + payload)
    assert ex["time_kind"][0] == calc.TIME_NONE and (ex["time"] == 0).all()
    assert rec["sensor_acce"][0, 1].tolist() == [2.0, 3.0, 4.0]


def test_several_frames_in_one_buffer_mixed_devices():
    a = full_pns_golden(frame=1, avatar=0)
    b = header(72, device=2, mask=0x01FF, frame=2, avatar=1) + pnl_block(0, time_word=5)
    c = full_pns_golden(frame=3, avatar=0)
    rec = calc.decode(a + b + c)
    assert rec["frame"].tolist() == [1, 2, 3]
    assert rec["avatar"].tolist() == [0, 1, 0]
    assert (rec["lost"][1] == LOST_UNKNOWN).all()
    assert rec["sensor_quat"][1, 0].tolist() == list(seg_values(0)["sensor_quat"])


def test_versions_accepted():
    for v in ((2, 0, 0, 0), (2, 0, 0, 1), (2, 0, 1, 0), (2, 1, 0, 3), (3, 0, 0, 0)):
        assert calc.decode(full_pns_golden(version=v)).shape == (1,)
        assert calc.parse_header(full_pns_golden(version=v)).version == v


def test_avatar_name_utf8_with_replacement():
    h = calc.parse_header(full_pns_golden(name="Zoë".encode() + b"\xff\0junk"))
    assert h.avatar_name == "Zoë\ufffd"
    enc = calc.encode(calc.decode(full_pns_golden()), avatar_name="é" * 20)
    assert calc.parse_header(enc).avatar_name == "é" * 16  # 32 bytes, cut on a character


def test_encode_rejects_a_name_without_utf8_form():
    with pytest.raises(ValueError, match=r"calc encode: avatar name 'A\\ud800' cannot be "
                       r"encoded as UTF-8") as info:
        calc.encode(full_record(), avatar_name="A\ud800")
    assert type(info.value) is ValueError
    with pytest.raises(ValueError, match="cannot be encoded as UTF-8"):
        calc.encode_batch(concat([full_record(), full_record()]), avatar_name="\udcff")


# --- decode_into ------------------------------------------------------------------------


def test_decode_into_ring_slot_and_stamps():
    data = full_pns_golden(frame=10) + full_pns_golden(frame=11)
    ring = empty_frames(8)
    ring["recv_mono_ns"] = 99
    n = calc.decode_into(data, ring[3:6], recv_mono_ns=123, recv_wall_ns=456)
    assert n == 2
    assert ring["frame"][3:5].tolist() == [10, 11]
    assert ring["recv_mono_ns"][3:5].tolist() == [123, 123]
    assert ring["recv_wall_ns"][3:5].tolist() == [456, 456]
    assert ring["recv_mono_ns"][5] == 99 and np.isnan(ring["bone_quat"][5]).all()
    ref = calc.decode(full_pns_golden(frame=10))
    ref["recv_mono_ns"], ref["recv_wall_ns"] = 123, 456
    assert ring[3:4].tobytes() == ref.tobytes()


def test_decode_into_partial_overwrites_stale_values():
    ring = calc.decode(full_pns_golden())
    mask = 0b0010_0001
    data = header(16, mask=mask) + struct.pack("<I3f", 1, 1.0, 2.0, 3.0)
    assert calc.decode_into(data, ring) == 1
    assert ring["lost"][0, 0] == 1 and (ring["lost"][0, 1:] == LOST_UNKNOWN).all()
    assert np.isnan(ring["bone_quat"]).all() and np.isnan(ring["joint_posi"][0, 1:]).all()


def test_decode_into_non_contiguous_and_too_small():
    data = full_pns_golden(frame=4)
    ring = np.zeros(6, FRAME_DTYPE)
    assert calc.decode_into(data, ring[::2]) == 1
    assert ring["frame"][0] == 4
    with pytest.raises(ValueError, match="out holds 1 frames, the data holds 2"):
        calc.decode_into(data + data, ring[:1])
    with pytest.raises(TypeError):
        calc.decode_into(data, np.zeros(2, np.float32))


# --- frame_length / parse_header ----------------------------------------------------------


def test_frame_length_contract():
    data = full_pns_golden()
    assert calc.frame_length(data[:1]) is None
    assert calc.frame_length(data[:63]) is None
    assert calc.frame_length(data[:64]) == 5256
    assert calc.frame_length(b"xx" + data, 2) == 5256
    with pytest.raises(BadStartToken):
        calc.frame_length(b"\xcf\xdd" + bytes(10))
    with pytest.raises(BadEndToken):
        calc.frame_length(data[:62] + b"\0\0")


# --- bad input: type and exact message ----------------------------------------------------


def _with(data: bytes, offset: int, raw: bytes) -> bytes:
    b = bytearray(data)
    b[offset:offset + len(raw)] = raw
    return bytes(b)


GOOD = full_pns_golden()


@pytest.mark.parametrize("mask", [0x01FF, 0x81FF, 0xFF00 | 0x00FF])
def test_unknown_mask_bits_decode_exactly_as_the_known_fields(mask: int) -> None:
    # Noitom's library decodes a PNS frame with mask 0x1FF exactly as 0xFF: where DataCount is
    # whole blocks of the known fields, the unknown bits are ignored (and said: see
    # calc.unknown_mask_bits, which the receiver notes).
    odd = _with(GOOD, 54, struct.pack("<H", mask))
    got, want = calc.decode(odd), calc.decode(GOOD)
    assert got.tobytes() == want.tobytes()
    assert calc.parse_header(odd).field_mask == mask
    assert calc.parse_header(odd).n_segments == 59
    assert calc.unknown_mask_bits(odd) == mask & ~0xFF
    assert calc.unknown_mask_bits(GOOD) == 0
    # a partial body with an unknown bit: still the known fields' blocks
    three = header(3 * 16, mask=0x0102) + GOOD[64:64 + 3 * 16]
    assert calc.decode(three)["sensor_quat"].shape == (1, 59, 4)
    assert calc.frame_length(odd) == len(GOOD)

BAD_CASES = [
    (b"", TooShort, "calc: 0 bytes, a header needs 64"),
    (GOOD[:63], TooShort, "calc: 63 bytes, a header needs 64"),
    (_with(GOOD, 0, b"\xff\xdd"), BadStartToken, "calc: start token FF DD, expected CF DC"),
    (_with(GOOD, 62, b"\xcf\xed"), BadEndToken, "calc: end token CF ED at +62, expected CF EC"),
    (full_pns_golden(version=(1, 1, 0, 1)), UnknownVersion,
     "calc: version 1.1.0.1 is not supported (major must be 2 or more)"),
    (_with(GOOD, 50, struct.pack("<I", 3)), UnknownDeviceType,
     "calc: device type 3, expected 1 (PNS) or 2 (PNL)"),
    (_with(GOOD, 50, struct.pack("<I", 0)), UnknownDeviceType,
     "calc: device type 0, expected 1 (PNS) or 2 (PNL)"),
    (_with(GOOD, 54, struct.pack("<H", 0)), BadFieldMask,
     "calc: field mask 0x0000 selects no field (zero block size)"),
    (header(59 * 92, mask=0x01FF) + bytes(59 * 92), BadFieldMask,
     "calc: field mask 0x01FF sets bits undefined for PNS (valid 0x00FF) and DataCount 5428 "
     "is not a whole number of the known fields' 88-byte blocks"),
    (header(76, device=2, mask=0x07FF) + bytes(76), BadFieldMask,
     "calc: field mask 0x07FF sets bits undefined for PNL (valid 0x03FF) and DataCount 76 "
     "is not a whole number of the known fields' 72-byte blocks"),
    (_with(GOOD, 6, struct.pack("<I", 5191)), BadDataCount,
     "calc: DataCount 5191 is not a whole number of 88-byte blocks"),
    (_with(GOOD, 6, struct.pack("<I", 0)), BadDataCount, "calc: DataCount 0 (no segment blocks)"),
    (_with(GOOD, 6, struct.pack("<I", 60 * 88)), TooManySegments,
     "calc: 60 segment blocks, at most 59"),
    (_with(GOOD, 6, struct.pack("<I", 0xFFFFFF * 88)), TooManySegments,
     "calc: 16777215 segment blocks, at most 59"),
    (GOOD[:-1], BadDataCount, "calc: DataCount 5192 needs 5256 bytes, the packet holds 5255"),
    (GOOD + b"\0", BadDataCount,
     "calc: DataCount 5192 leaves 1 trailing bytes that are not a frame (5257 bytes held)"),
    (GOOD + GOOD[:10], TooShort, "calc: 10 bytes, a header needs 64"),
    (full_pns_golden(lost_words=[0] * 7 + [2] + [0] * 51), BadLostWord,
     "calc: segment 7 (Spine): Lost word 0x00000002 is not 0/1 (u32) or 0.0/1.0 (float32)"),
    (full_pns_golden(lost_words=[0] * 58 + [0x40000000]), BadLostWord,
     "calc: segment 58 (LeftHandPinky3): Lost word 0x40000000 is not 0/1 (u32) or 0.0/1.0 "
     "(float32)"),
    (_with(GOOD, 64 + 88 * 12 + 4 * 18, struct.pack("<f", float("nan"))), NonFiniteValue,
     "calc: segment 12 (Head): bone_quat is not finite"),
    (_with(GOOD, 64 + 88 * 0 + 4 * 1, struct.pack("<f", float("-inf"))), NonFiniteValue,
     "calc: segment 0 (Hips): sensor_quat is not finite"),
    (_with(GOOD, 64 + 88 * 30 + 4 * 16, struct.pack("<f", float("inf"))), NonFiniteValue,
     "calc: segment 30 (RightHandRing2): joint_posi is not finite"),
]


@pytest.mark.parametrize(("data", "exc", "message"), BAD_CASES)
def test_bad_input(data, exc, message):
    with pytest.raises(exc) as info:
        calc.decode(data)
    assert str(info.value) == message
    assert isinstance(info.value, DecodeError) and info.value.kind == exc.kind
    out = empty_frames(2)
    with pytest.raises(exc):
        calc.decode_into(data, out)


def test_nonfinite_in_partial_mask_and_pnl_extras():
    mask = 0b0010_0001
    data = header(16, mask=mask) + struct.pack("<I3f", 0, 1.0, float("nan"), 3.0)
    with pytest.raises(NonFiniteValue, match=r"^calc: segment 0 \(Hips\): joint_posi is not"):
        calc.decode(data)
    assert np.isnan(calc.decode(data, allow_nonfinite=True)["joint_posi"][0, 0, 1])
    bad = _with(header(72, device=2, mask=0x01FF) + pnl_block(0, time_word=0), 64 + 4 * 13,
                struct.pack("<f", float("nan")))
    calc.decode(bad)  # compass is not part of the record
    with pytest.raises(NonFiniteValue, match=r"segment 0 \(Hips\): compass is not finite"):
        calc.decode_pnl(bad)
    assert np.isnan(calc.decode_pnl(bad, allow_nonfinite=True)[1]["compass"][0, 0, 0])


def test_allow_nonfinite_keeps_bit_patterns():
    payload_nan = struct.pack("<I", 0x7FC01234)
    data = _with(GOOD, 64 + 4 * 5, payload_nan)
    rec = calc.decode(data, allow_nonfinite=True)
    assert rec["sensor_gyro"][0, 0, 0:1].view("<u4")[0] == 0x7FC01234


def test_messages_name_legacy_segments():
    data = _with(GOOD, 64 + 88 * 10 + 4 * 1, struct.pack("<f", float("nan")))
    with pytest.raises(NonFiniteValue, match=r"segment 10 \(Spine3\)"):
        calc.decode(data, skeleton=LEGACY)


# --- encoder options ----------------------------------------------------------------------


def full_record(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    f = empty_frames(1)
    for name in FLOAT_FIELDS:
        f[name] = rng.standard_normal(f[name].shape).astype(np.float32)
    f["lost"] = rng.integers(0, 2, (1, 59))
    f["frame"], f["avatar"] = 1234, 3
    return f


def test_encode_default_is_full_pns():
    f = full_record()
    data = calc.encode(f)
    h = calc.parse_header(data)
    assert (h.version, h.device_type, h.field_mask, h.data_count, h.n_segments) == (
        (2, 0, 1, 0), 1, 0xFF, 5192, 59)
    assert (h.frame_index, h.avatar_index) == (1234, 3)
    assert len(data) == 5256
    words = np.frombuffer(data, "<u4", offset=64).reshape(59, 22)
    assert words[:, 0].tolist() == f["lost"][0].tolist()  # Lost as u32 0/1
    assert (words[:, 21] == 0).all()  # the unknown tail word
    assert calc.decode(data).tobytes() == f.tobytes()


def test_encode_refusals():
    f = full_record()
    f["lost"][0, 4] = LOST_UNKNOWN
    with pytest.raises(ValueError, match="Lost is unknown"):
        calc.encode(f)
    assert calc.decode(calc.encode(f, unknown_lost=0))["lost"][0, 4] == 0
    assert calc.decode(calc.encode(f, field_mask=0xFE))["lost"][0, 4] == LOST_UNKNOWN
    f["lost"][0, 4] = 7
    with pytest.raises(ValueError, match="Lost values must be 0, 1 or LOST_UNKNOWN"):
        calc.encode(f)
    g = full_record()
    g["joint_velo"][0, 9, 1] = np.nan
    with pytest.raises(ValueError, match="segment 9: joint_velo is not finite"):
        calc.encode(g)
    assert np.isnan(calc.decode(calc.encode(g, allow_nonfinite=True),
                                allow_nonfinite=True)["joint_velo"][0, 9, 1])
    assert calc.decode(calc.encode(g, field_mask=0xEF))["frame"][0] == 1234
    for kw, msg in (
        ({"field_mask": 0x100}, "field mask 0x0100 is not valid for pns"),
        ({"field_mask": 0}, "field mask 0x0000 is not valid for pns"),
        ({"device": "xyz"}, "device must be 'pns' or 'pnl'"),
        ({"n_segments": 60}, "n_segments must be 1..59"),
        ({"version": (1, 0, 0, 0)}, "Calc needs major 2 or more"),
        ({"lost_as": "f64"}, "lost_as must be"),
    ):
        with pytest.raises(ValueError, match=msg):
            calc.encode(full_record(), **kw)
    with pytest.raises(ValueError, match="encode takes one frame, got 2"):
        calc.encode(empty_frames(2))


# --- round trips --------------------------------------------------------------------------

finite_f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)


@st.composite
def records(draw):
    f = empty_frames(1)
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    scale = draw(st.sampled_from([1e-30, 1.0, 1e30]))
    for name in FLOAT_FIELDS:
        f[name] = (rng.standard_normal(f[name].shape) * scale).astype(np.float32)
    f["sensor_quat"][0, 0, 0] = draw(finite_f32)
    f["lost"] = rng.integers(0, 2, (1, 59))
    f["frame"] = draw(st.integers(0, 2**32 - 1))
    f["avatar"] = draw(st.integers(0, 2**32 - 1))
    return f


@settings(max_examples=60, deadline=None)
@given(
    f=records(),
    mask=st.integers(1, 0xFF),
    n=st.integers(1, 59),
    lost_as=st.sampled_from(["u32", "f32"]),
    # Encodable names only (no lone surrogates), short enough not to be cut at 32 bytes.
    name=st.text(st.characters(exclude_categories=("Cs",), exclude_characters="\0"),
                 max_size=12).filter(lambda s: len(s.encode()) <= 32),
)
def test_roundtrip_pns(f, mask, n, lost_as, name):
    data = calc.encode(f, field_mask=mask, n_segments=n, lost_as=lost_as, avatar_name=name)
    h = calc.parse_header(data)
    assert h.n_segments == n and h.field_mask == mask and h.avatar_name == name
    assert calc.frame_length(data) == len(data)
    got = calc.decode(data)
    assert got["frame"][0] == f["frame"][0] and got["avatar"][0] == f["avatar"][0]
    for bit, name_ in enumerate(FLOAT_FIELDS, start=1):
        if mask & (1 << bit):
            np.testing.assert_array_equal(got[name_][0, :n], f[name_][0, :n])
            assert np.isnan(got[name_][0, n:]).all()
        else:
            assert np.isnan(got[name_]).all()
    if mask & 1:
        assert got["lost"][0, :n].tolist() == f["lost"][0, :n].tolist()
        assert (got["lost"][0, n:] == LOST_UNKNOWN).all()
    else:
        assert (got["lost"] == LOST_UNKNOWN).all()
    out = empty_frames(1)
    assert calc.decode_into(data, out) == 1 and out.tobytes() == got.tobytes()


@settings(max_examples=40, deadline=None)
@given(f=records(), mask=st.integers(1, 0x3FF), n=st.integers(1, 59),
       seed=st.integers(0, 2**32 - 1))
def test_roundtrip_pnl(f, mask, n, seed):
    rng = np.random.default_rng(seed)
    ex = np.zeros(1, calc.PNL_EXTRAS_DTYPE)[0]
    ex["sensor_id"] = rng.integers(0, 2**32, 59)
    ex["compass"] = rng.standard_normal((59, 3))
    ex["temperature"] = rng.standard_normal(59)
    ex["time"] = rng.integers(0, 2**32, 59)
    ex["unread0"] = rng.integers(0, 2**32, 59)
    ex["unread2"] = rng.integers(0, 2**32, 59)
    data = calc.encode(f, device="pnl", field_mask=mask, n_segments=n, extras=ex)
    rec, got = calc.decode_pnl(data)
    rec, got = rec[0], got[0]
    assert (rec["lost"] == LOST_UNKNOWN).all()
    for bit, name in ((3, "sensor_quat"), (4, "sensor_gyro"), (5, "sensor_acce")):
        if mask & (1 << bit):
            np.testing.assert_array_equal(rec[name][:n], f[name][0, :n])
        else:
            assert np.isnan(rec[name]).all()
    for bit, name in ((0, "unread0"), (1, "sensor_id"), (2, "unread2"), (6, "compass"),
                      (7, "temperature")):
        if mask & (1 << bit):
            np.testing.assert_array_equal(got[name][:n], ex[name][:n])
    if mask & 0x300:
        np.testing.assert_array_equal(got["time"][:n], ex["time"][:n])
        assert got["time_kind"] == (mask >> 8)
    else:
        assert got["time_kind"] == calc.TIME_NONE


def test_block_dtype_matches_layout():
    dt = calc.block_dtype(1, 0xFF)
    assert dt.itemsize == 88 and dt.names == (
        "lost", "sensor_quat", "sensor_gyro", "sensor_acce", "joint_velo", "joint_posi",
        "bone_quat", "tail")
    blocks = np.frombuffer(GOOD, dt, 59, 64)
    assert blocks["joint_posi"][5].tolist() == list(seg_values(5)["joint_posi"])
    assert calc.block_dtype(2, 0x3FF).itemsize == 72
    assert calc.block_size(2, 0x300) == 4 and calc.block_size(1, 0) == 0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), lost_as=st.sampled_from(["u32", "f32"]),
       n=st.integers(1, 59), name=st.sampled_from(["", "Bob", "é" * 20]))
def test_encode_batch_matches_encode(seed, lost_as, n, name):
    rng = np.random.default_rng(seed)
    frames = np.concatenate([full_record(int(s)) for s in rng.integers(0, 1000, 12)])
    frames["frame"] = np.arange(12) + 2**32 - 3  # wraps modulo 2^32 on the wire
    masks = rng.choice([0xFF, 0xFE, 0x21, 0x80, 0x7F], size=12)
    got = calc.encode_batch(frames, field_masks=masks, lost_as=lost_as, n_segments=n,
                            avatar_name=name)
    want = [calc.encode(f, field_mask=int(m), lost_as=lost_as, n_segments=n, avatar_name=name)
            for f, m in zip(frames, masks, strict=True)]
    assert got == want


def test_encode_batch_refusals_and_pnl():
    frames = np.concatenate([full_record(s) for s in range(4)])
    assert calc.encode_batch(frames[:0]) == []
    frames["lost"][2, 5] = LOST_UNKNOWN
    with pytest.raises(ValueError, match="Lost is unknown"):
        calc.encode_batch(frames)
    got = calc.encode_batch(frames, unknown_lost=1)
    assert calc.decode(got[2])["lost"][0, 5] == 1
    frames["bone_quat"][3, 0, 0] = np.nan
    with pytest.raises(ValueError, match="segment 0: bone_quat is not finite"):
        calc.encode_batch(frames, unknown_lost=1)
    with pytest.raises(ValueError, match="field mask 0x0100 is not valid"):
        calc.encode_batch(frames, field_masks=[0xBF, 0xBF, 0x100, 0xBF], unknown_lost=1)
    pnl = calc.encode_batch(frames, device="pnl")
    assert pnl == [calc.encode(f, device="pnl") for f in frames]


def test_bytes_like_inputs():
    data = full_pns_golden(frame=3)
    ref = calc.decode(data)
    for buf in (bytearray(data), memoryview(data), memoryview(bytearray(b"xx" + data))[2:]):
        assert calc.decode(buf).tobytes() == ref.tobytes()
        out = empty_frames(1)
        assert calc.decode_into(buf, out) == 1 and out.tobytes() == ref.tobytes()
        assert calc.frame_length(buf) == len(data)
        assert calc.parse_header(buf).frame_index == 3
    two = bytearray(data + data)
    assert len(calc.decode_pnl(memoryview(two))[1]) == 2


def test_decode_pnl_on_pns_and_extras_refusal():
    rec, ex = calc.decode_pnl(full_pns_golden(tail=0xDEADBEEF, frame=8, avatar=2))
    assert rec["lost"][0].tolist() == [k % 2 for k in range(59)]
    assert (ex["device"][0], ex["frame"][0], ex["avatar"][0], ex["n_segments"][0]) == (1, 8, 2, 59)
    assert (ex["tail"][0] == 0xDEADBEEF).all() and (ex["sensor_id"][0] == 0).all()
    assert np.isnan(ex["compass"]).all() and np.isnan(ex["temperature"]).all()
    assert ex["time_kind"][0] == calc.TIME_NONE
    extras = np.zeros(1, calc.PNL_EXTRAS_DTYPE)[0]
    extras["compass"] = 1.0
    extras["temperature"][4] = np.inf
    f = full_record()
    with pytest.raises(ValueError, match="extras temperature is not finite"):
        calc.encode(f, device="pnl", extras=extras)
    data = calc.encode(f, device="pnl", extras=extras, field_mask=0x7F)  # no temperature
    assert calc.decode_pnl(data)[1]["compass"][0, 58].tolist() == [1.0, 1.0, 1.0]


def test_time_word_encoders_check_their_ranges_and_versions():
    # one implementation with the BVH codec: the same bit layout and the same range checks
    assert calc.encode_timecode(23, 59, 59, 1023, 31) == bvh.encode_smpte(23, 59, 59, 1023, 31)
    with pytest.raises(ValueError, match="hour 32 does not fit in 5 bits"):
        calc.encode_timecode(32, 0, 0, 0)
    with pytest.raises(ValueError, match="millisecond 8192 does not fit in 13 bits"):
        calc.encode_walltime(0, 0, 0, 8192)
    # a PNL time word that the stated version cannot carry is refused, not silently unread
    rec = empty_frames(1, fill_nan=False)[0]
    rec["sensor_quat"][:] = (0.0, 0.0, 0.0, 1.0)
    ex = np.zeros(1, calc.PNL_EXTRAS_DTYPE)[0]
    ex["time_kind"], ex["time"] = calc.TIME_WALL, calc.encode_walltime(1, 2, 3, 4)
    with pytest.raises(ValueError, match=r"PNL time words need 2\.0\.1\.0"):
        calc.encode(rec, device="pnl", extras=ex, version=(2, 0, 0, 1))
    _, back = calc.decode_pnl(calc.encode(rec, device="pnl", extras=ex))
    assert back["time_kind"][0] == calc.TIME_WALL
    assert calc.decode_walltime(int(back["time"][0, 0])) == (1, 2, 3, 4)

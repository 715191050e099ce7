"""BVH binary codec: golden bytes written by hand from docs/PROTOCOL.md, bad input, round trips."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream import quat
from mocapstream.codecs import bvh
from mocapstream.codecs.errors import (
    BadDataCount,
    BadEndToken,
    BadStartToken,
    DecodeError,
    NonFiniteValue,
    Oversized,
    TooShort,
    TrailerTooShort,
    UnknownVersion,
)
from mocapstream.skeleton import LEGACY

LEGACY_FMT = "<HBBBBIIII32sIIH"  # token, build, revision, minor, major, count, disp, ref,
#                                  avatar, name, reserved, reserved, token
STUDIO_FMT = "<HBBBBHBBI32sIIIIH"  # token, build, revision, minor, major, count, disp, ref,
#                                    avatar, name, frame, reserved, timecode, flags, token


def floats(n: int, start: float = -20.0, step: float = 0.25) -> list[float]:
    return [start + step * i for i in range(n)]


def pack_floats(values: list[float]) -> bytes:
    return struct.pack(f"<{len(values)}f", *values)


def legacy_frame(values, *, disp=0, ref=0, avatar=7, name=b"Legacy", version=(0, 0, 0, 1)):
    build, revision, minor, major = version
    head = struct.pack(LEGACY_FMT, 0xDDFF, build, revision, minor, major, len(values), disp, ref,
                       avatar, name, 0, 0, 0xEEFF)
    return head + pack_floats(values)


def studio_frame(values, *, disp=1, ref=0, avatar=2, name=b"Studio", frame=1234, timecode=0,
                 flags=0, version=(1, 0, 1, 1), count=None):
    build, revision, minor, major = version
    head = struct.pack(STUDIO_FMT, 0xDDFF, build, revision, minor, major,
                       len(values) if count is None else count, disp, ref, avatar, name, frame,
                       0, timecode, flags, 0xEEFF)
    return head + pack_floats(values)


def f32(values) -> np.ndarray:
    return np.array(values, dtype=np.float32)


# --- golden vectors -------------------------------------------------------------------------


def test_golden_legacy_header_without_disp():
    values = floats(180)
    data = legacy_frame(values)
    assert len(data) == 64 + 720
    (pose,) = bvh.decode(data, skeleton=LEGACY)
    assert pose.version == (1, 0, 0, 0)
    assert pose.frame_index is None
    assert (pose.avatar_index, pose.avatar_name) == (7, "Legacy")
    assert pose.timecode == 0 and pose.timecode_kind is None
    assert pose.with_disp is False and pose.reference is None
    assert pose.rigid_bodies == [] and pose.grounding is None
    assert pose.skeleton == "legacy"
    assert np.array_equal(pose.translation[0], f32(values[:3]))
    assert np.isnan(pose.translation[1:]).all()
    assert np.array_equal(pose.euler, f32(values[3:]).reshape(59, 3))
    assert pose.euler[0, 0] == -19.25 and pose.euler[58, 2] == 24.75
    assert bvh.frame_length(data) == 784


def test_golden_legacy_header_with_disp():
    values = floats(354)
    data = legacy_frame(values, disp=1, version=(1, 0, 0, 0))  # version 0.0.0.1
    (pose,) = bvh.decode(data)
    assert pose.version == (0, 0, 0, 1)
    assert pose.with_disp is True and pose.frame_index is None
    joints = f32(values).reshape(59, 6)
    assert np.array_equal(pose.translation, joints[:, :3])
    assert np.array_equal(pose.euler, joints[:, 3:])


def test_golden_studio_header_with_disp_and_smpte_timecode():
    tc = 5 | (30 << 10) | (12 << 16) | (9 << 22) | (3 << 27)
    values = floats(354, start=-100.0, step=0.5)
    data = studio_frame(values, timecode=tc)
    assert data[:6] == b"\xff\xdd\x01\x00\x01\x01" and data[62:64] == b"\xff\xee"
    (pose,) = bvh.decode(data)
    assert pose.version == (1, 1, 0, 1)
    assert (pose.avatar_index, pose.avatar_name, pose.frame_index) == (2, "Studio", 1234)
    assert pose.timecode == tc and pose.timecode_kind == "smpte"
    assert pose.smpte == bvh.SmpteTime(hour=9, minute=12, second=30, frame=5, rate_code=3)
    assert pose.wall_time is None
    joints = f32(values).reshape(59, 6)
    assert np.array_equal(pose.translation, joints[:, :3])
    assert np.array_equal(pose.euler, joints[:, 3:])
    assert pose.translation[0].tolist() == [-100.0, -99.5, -99.0]
    assert pose.euler[0].tolist() == [-98.5, -98.0, -97.5]
    assert pose.rotation_order == "YXZ"


def test_golden_studio_header_without_disp():
    values = floats(180, start=1.0, step=1.0)
    data = studio_frame(values, disp=0, frame=0xFFFFFFFF)
    (pose,) = bvh.decode(data, rotation_order="ZXY")
    assert pose.frame_index == 0xFFFFFFFF and pose.with_disp is False
    assert pose.translation[0].tolist() == [1.0, 2.0, 3.0]
    assert np.isnan(pose.translation[1:]).all()
    assert pose.euler[0].tolist() == [4.0, 5.0, 6.0]
    assert pose.euler[1].tolist() == [7.0, 8.0, 9.0]
    assert pose.euler[58].tolist() == [178.0, 179.0, 180.0]
    assert pose.rotation_order == "ZXY"


def test_golden_with_reference_is_skipped_and_exposed():
    reference = [10.0, 20.0, 30.0, 1.0, 2.0, 3.0]
    body = floats(354)
    data = studio_frame(reference + body, ref=1)
    assert len(data) == 64 + 360 * 4
    (pose,) = bvh.decode(data)
    assert pose.reference.tolist() == reference
    joints = f32(body).reshape(59, 6)
    assert np.array_equal(pose.translation, joints[:, :3])  # no shift by the reference node
    assert np.array_equal(pose.euler, joints[:, 3:])
    # the no-disp layout with reference: 186
    data = legacy_frame(reference + floats(180), ref=1)
    (pose,) = bvh.decode(data)
    assert pose.reference.tolist() == reference
    assert pose.translation[0].tolist() == [-20.0, -19.75, -19.5]


def rigid_body_bytes(rid, u1, u2, status, pos, rot) -> bytes:
    return struct.pack("<iIIi3f4f", rid, u1, u2, status, *pos, *rot)


def test_golden_2x_trailer_rigid_bodies_grounding_wall_time():
    wall = 14 | (25 << 5) | (59 << 12) | (123 << 19)
    flags = (1 << 31) | (1 << 30)
    values = floats(354)
    trailer = (
        struct.pack("<I", 2)
        + rigid_body_bytes(-1, 7, 8, 1, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0))
        + rigid_body_bytes(42, 0, 0xFFFFFFFF, -3, (-1.5, 0.5, 100.0), (0.5, 0.5, 0.5, 0.5))
        + struct.pack("<I", 1)
        + struct.pack("<II30f", 3, 17, *floats(30, 0.0, 1.0))
        + struct.pack("<I", 2)
        + struct.pack("<2I", 3, 6)
    )
    assert len(trailer) == 4 + 88 + 4 + 128 + 4 + 8
    data = studio_frame(values, version=(4, 0, 1, 2), timecode=wall, flags=flags) + trailer
    assert bvh.frame_length(data) == len(data)
    (pose,) = bvh.decode(data)
    assert pose.version == (2, 1, 0, 4)
    assert pose.timecode_kind == "wall"
    assert pose.wall_time == bvh.WallTime(hour=14, minute=25, second=59, millisecond=123)
    assert pose.smpte is None
    a, b = pose.rigid_bodies
    assert (a.id, a.unknown1, a.unknown2, a.status) == (-1, 7, 8, 1)
    assert a.position.tolist() == [1.0, 2.0, 3.0] and a.rotation.tolist() == [0, 0, 0, 1]
    assert (b.id, b.unknown2, b.status) == (42, 0xFFFFFFFF, -3)
    assert b.position.tolist() == [-1.5, 0.5, 100.0]
    g = pose.grounding
    assert len(g.records) == 1
    assert (int(g.records[0]["joint_tag"]), int(g.records[0]["lowest_index"])) == (3, 17)
    assert g.records[0]["values"].tolist() == floats(30, 0.0, 1.0)
    assert g.grounded == (3, 6)
    assert np.array_equal(pose.euler, f32(values).reshape(59, 6)[:, 3:])
    # the ring's record keeps what the word means, so a ring reader can tell wall time
    ring = np.zeros(1, bvh.POSE_DTYPE)
    assert bvh.decode_into(data, ring) == 1
    assert ring["timecode"][0] == wall and ring["timecode_kind"][0] == bvh.TIMECODE_WALL
    assert bvh.poses_to_array([pose])["timecode_kind"][0] == bvh.TIMECODE_WALL


def test_golden_2x_without_flags_has_smpte_and_no_grounding():
    data = studio_frame(floats(180), disp=0, version=(0, 0, 0, 2), timecode=77) + struct.pack(
        "<I", 0
    )
    (pose,) = bvh.decode(data)
    assert pose.version == (2, 0, 0, 0)
    assert pose.timecode_kind == "smpte" and pose.smpte.frame == 77
    ring = np.zeros(2, bvh.POSE_DTYPE)
    assert bvh.decode_into(data + data, ring) == 2
    assert ring["timecode_kind"].tolist() == [bvh.TIMECODE_SMPTE] * 2
    assert pose.rigid_bodies == [] and pose.grounding is None
    assert bvh.frame_length(data) == 64 + 720 + 4


def test_golden_reserved_word_ignored_below_2x():
    # In 1.1 the word at 58 is reserved: bit 31 there must not turn the time code into wall time.
    data = studio_frame(floats(354), timecode=5, flags=1 << 31)
    (pose,) = bvh.decode(data)
    assert pose.timecode_kind == "smpte"
    assert bvh.frame_length(data) == 64 + 354 * 4


def test_several_frames_per_datagram():
    a = studio_frame(floats(354), frame=1)
    b = studio_frame(floats(180), disp=0, frame=2)
    c = legacy_frame(floats(180), avatar=3)
    d = studio_frame(floats(180), disp=0, version=(0, 0, 0, 2)) + struct.pack("<I", 0)
    poses = bvh.decode(a + b + d + c)
    assert [p.frame_index for p in poses] == [1, 2, 1234, None]
    assert [p.with_disp for p in poses] == [True, False, False, False]
    assert poses[3].avatar_index == 3
    assert bvh.frame_length(a + b, len(a)) == len(b)


def test_rotation_composition_golden():
    euler = np.zeros((59, 3), np.float32)
    euler[1] = (90.0, 0.0, 0.0)  # YXZ: 90 degrees about Y
    euler[2] = (90.0, 90.0, 0.0)
    values = np.concatenate((np.zeros((59, 3), np.float32), euler), axis=1).reshape(-1)
    (pose,) = bvh.decode(studio_frame(values.tolist()), rotation_order="YXZ")
    h = math.sqrt(0.5)
    np.testing.assert_allclose(pose.quat[0], [0, 0, 0, 1], atol=1e-7)
    np.testing.assert_allclose(pose.quat[1], [0, h, 0, h], atol=1e-7)
    # q_Y(90) * q_X(90) = (0, h, 0, h) * (h, 0, 0, h) = (0.5, 0.5, -0.5, 0.5)
    np.testing.assert_allclose(pose.quat[2], [0.5, 0.5, -0.5, 0.5], atol=1e-7)
    (pose,) = bvh.decode(studio_frame(values.tolist()), rotation_order="XYZ")
    # q_X(90) * q_Y(90) = (0.5, 0.5, 0.5, 0.5)
    np.testing.assert_allclose(pose.quat[2], [0.5, 0.5, 0.5, 0.5], atol=1e-7)


@pytest.mark.parametrize("order", quat.ROTATION_ORDERS)
def test_quat_matches_quat_from_euler_for_every_order(order):
    rng = np.random.default_rng(5)
    values = np.concatenate(
        (rng.normal(size=(59, 3)), rng.uniform(-180, 180, (59, 3))), axis=1
    ).astype(np.float32)
    (pose,) = bvh.decode(studio_frame(values.reshape(-1).tolist()), rotation_order=order)
    expected = quat.from_euler(values[:, 3:].astype(np.float64), order)
    np.testing.assert_allclose(pose.quat, expected, atol=2e-7)
    assert pose.quat.dtype == np.float32


def test_decode_copies_from_mutable_buffers():
    buf = bytearray(studio_frame(floats(354)))
    (pose,) = bvh.decode(buf)
    buf[64:68] = struct.pack("<f", 999.0)
    assert pose.translation[0, 0] == -20.0


def test_decode_into_fills_pose_dtype_and_matches_decode():
    a = studio_frame(floats(354), frame=9, timecode=33)
    b = legacy_frame(floats(180), avatar=4)
    out = np.zeros(4, bvh.POSE_DTYPE)
    assert bvh.decode_into(a + b, out, rotation_order="ZYX") == 2
    poses = bvh.decode(a + b, rotation_order="ZYX")
    assert out["frame"].tolist()[:2] == [9, -1]
    assert out["avatar"].tolist()[:2] == [2, 4]
    assert out["timecode"].tolist()[:2] == [33, 0]
    for rec, pose in zip(out[:2], poses, strict=True):
        assert np.array_equal(rec["euler"], pose.euler)
        np.testing.assert_array_equal(rec["translation"], pose.translation)
        np.testing.assert_allclose(rec["quat"], pose.quat, atol=1e-7)
    assert out["frame"][2] == 0  # untouched
    fast = np.zeros(2, bvh.POSE_DTYPE)
    assert bvh.decode_into(a + b, fast, rotation_order="ZYX", with_quat=False) == 2
    assert np.isnan(fast["quat"]).all() and np.array_equal(fast["euler"], out["euler"][:2])
    with pytest.raises(ValueError, match="out holds 1 poses, data has 2 frames"):
        bvh.decode_into(a + b, np.zeros(1, bvh.POSE_DTYPE))
    before = out.copy()
    with pytest.raises(TooShort):
        bvh.decode_into(a + b[:100], out)
    for name in bvh.POSE_DTYPE.names:  # nothing written on error
        assert np.array_equal(out[name], before[name], equal_nan=True), name


def test_poses_to_array():
    poses = bvh.decode(studio_frame(floats(354), frame=5) + legacy_frame(floats(180)))
    arr = bvh.poses_to_array(poses)
    assert arr.dtype == bvh.POSE_DTYPE and arr["frame"].tolist() == [5, -1]
    assert np.array_equal(arr["euler"][1], poses[1].euler)
    assert np.array_equal(arr["quat"][0], poses[0].quat)


def test_timecode_helpers():
    word = bvh.encode_smpte(23, 59, 59, 1023, 31)
    assert bvh.decode_smpte(word) == (23, 59, 59, 1023, 31)
    assert bvh.decode_wall_time(bvh.encode_wall_time(23, 59, 59, 999)) == (23, 59, 59, 999)
    with pytest.raises(ValueError, match="hour 32 does not fit in 5 bits"):
        bvh.encode_smpte(32, 0, 0, 0)


# --- bad input ------------------------------------------------------------------------------


GOOD = studio_frame(floats(354))
GOOD_2X = studio_frame(floats(354), version=(4, 0, 1, 2), flags=1 << 30)


def with_bytes(data: bytes, offset: int, new: bytes) -> bytes:
    return data[:offset] + new + data[offset + len(new):]


@pytest.mark.parametrize(
    ("data", "error", "message"),
    [
        (b"", TooShort, "BVH header needs 64 bytes, got 0"),
        (GOOD[:12], TooShort, "BVH header needs 64 bytes, got 12"),
        (GOOD[:100], TooShort, "BVH frame needs 1480 bytes, got 100"),
        (GOOD + GOOD[:70], TooShort, "BVH frame needs 1480 bytes, got 70"),
        (with_bytes(GOOD, 0, b"\xff\xdc"), BadStartToken, "BVH start token is ffdc, not ffdd"),
        (GOOD + b"\x00" * 64, BadStartToken, "BVH start token is 0000, not ffdd"),
        (with_bytes(GOOD, 62, b"\xcf\xec"), BadEndToken, "BVH end token is cfec, not ffee"),
        (with_bytes(GOOD, 2, bytes([0, 0, 0, 3])), UnknownVersion, "unknown BVH version 3.0.0.0"),
        (with_bytes(GOOD, 2, bytes([9, 8, 7, 255])), UnknownVersion,
         "unknown BVH version 255.7.8.9"),
        (studio_frame(floats(180)), BadDataCount,
         "BVH DataCount 180 does not match WithDisp=1 WithReference=0 (354 floats)"),
        (studio_frame(floats(354), ref=1), BadDataCount,
         "BVH DataCount 354 does not match WithDisp=1 WithReference=1 (360 floats)"),
        (studio_frame(floats(354), disp=0), BadDataCount,
         "BVH DataCount 354 does not match WithDisp=0 WithReference=0 (180 floats)"),
        (with_bytes(legacy_frame(floats(180)), 6, struct.pack("<I", 0xFFFFFFFF)), BadDataCount,
         "BVH DataCount 4294967295 does not match WithDisp=0 WithReference=0 (180 floats)"),
        (GOOD_2X, TrailerTooShort, "BVH trailer too short for the rigid-body count"),
        (GOOD_2X + struct.pack("<I", 2) + b"\0" * 50, TrailerTooShort,
         "BVH trailer too short for 2 rigid bodies"),
        (GOOD_2X + struct.pack("<I", 0), TrailerTooShort,
         "BVH trailer too short for the grounding count"),
        (GOOD_2X + struct.pack("<II", 0, 1), TrailerTooShort,
         "BVH trailer too short for 1 grounding records"),
        (GOOD_2X + struct.pack("<III", 0, 0, 3) + b"\0" * 8, TrailerTooShort,
         "BVH trailer too short for 3 grounded joints"),
        (GOOD_2X + struct.pack("<I", 0xFFFFFFFF), Oversized,
         "BVH rigid-body count 4294967295 exceeds 256"),
        (GOOD_2X + struct.pack("<II", 0, 65), Oversized, "BVH grounding count 65 exceeds 64"),
        (GOOD_2X + struct.pack("<III", 0, 0, 1000), Oversized,
         "BVH grounded-joint count 1000 exceeds 64"),
        (with_bytes(GOOD, 64 + 40, struct.pack("<f", float("nan"))), NonFiniteValue,
         "BVH payload float 10 is nan"),
        (with_bytes(GOOD, 64 + 4 * 353, struct.pack("<f", float("-inf"))), NonFiniteValue,
         "BVH payload float 353 is -inf"),
    ],
)
def test_bad_input(data, error, message):
    with pytest.raises(error) as info:
        bvh.decode(data)
    assert str(info.value) == message
    assert isinstance(info.value, DecodeError)


@pytest.mark.filterwarnings("ignore:overflow encountered in dot:RuntimeWarning")
def test_huge_finite_values_are_accepted():
    data = with_bytes(GOOD, 64, struct.pack("<f", 3e38))
    (pose,) = bvh.decode(data)
    assert pose.translation[0, 0] == np.float32(3e38)


def test_frame_length_incremental():
    assert bvh.frame_length(b"") is None
    assert bvh.frame_length(b"\xff") is None
    assert bvh.frame_length(GOOD[:5]) is None
    assert bvh.frame_length(GOOD[:63]) is None
    assert bvh.frame_length(GOOD[:64]) == len(GOOD)  # the header alone says the length
    with pytest.raises(BadStartToken):
        bvh.frame_length(b"\x00")
    with pytest.raises(BadStartToken):
        bvh.frame_length(b"\xff\x00")
    with pytest.raises(UnknownVersion):
        bvh.frame_length(with_bytes(GOOD, 2, bytes([0, 0, 0, 3]))[:6])
    with pytest.raises(BadEndToken):
        bvh.frame_length(with_bytes(GOOD, 62, b"\0\0")[:64])
    with pytest.raises(BadDataCount):
        bvh.frame_length(studio_frame(floats(180))[:64])


def test_frame_length_walks_the_2x_trailer():
    full = (GOOD_2X + struct.pack("<I", 1) + rigid_body_bytes(1, 0, 0, 0, (0, 0, 0), (0, 0, 0, 1))
            + struct.pack("<I", 1) + b"\0" * 128 + struct.pack("<II", 1, 9))
    assert bvh.frame_length(full) == len(full)
    for cut in range(len(GOOD_2X) - 4, len(full)):
        assert bvh.frame_length(full[:cut]) is None, cut
    assert bvh.frame_length(b"junk" + full + b"more", 4) == len(full)
    # A count above the cap is rejected as soon as the count is held, not waited for.
    with pytest.raises(Oversized):
        bvh.frame_length(GOOD_2X + struct.pack("<I", 10**6))


# --- encode ---------------------------------------------------------------------------------


def make_pose(**kw) -> bvh.Pose:
    rng = np.random.default_rng(2)
    args = dict(
        avatar_index=1, avatar_name="Av", frame_index=3,
        translation=rng.normal(size=(59, 3)).astype(np.float32),
        euler=rng.uniform(-90, 90, (59, 3)).astype(np.float32),
    )
    args.update(kw)
    return bvh.Pose(**args)


def test_encode_matches_golden_bytes():
    values = floats(354)
    joints = f32(values).reshape(59, 6)
    pose = make_pose(avatar_index=2, avatar_name="Studio", frame_index=1234,
                     translation=joints[:, :3], euler=joints[:, 3:], timecode=99,
                     timecode_kind="smpte")
    assert bvh.encode(pose) == studio_frame(values, timecode=99)
    legacy = make_pose(avatar_index=7, avatar_name="Legacy", frame_index=None,
                       translation=joints[:, :3], euler=joints[:, 3:])
    no_disp = [*joints[0, :3].tolist(), *joints[:, 3:].reshape(-1).tolist()]
    assert bvh.encode(legacy, header="bvh-legacy", with_disp=False) == legacy_frame(
        no_disp, version=(0, 0, 0, 1)
    )


@pytest.mark.parametrize(
    ("kwargs", "pose_kw", "message"),
    [
        ({"header": "calc"}, {}, "header must be one of bvh, bvh-legacy, not 'calc'"),
        ({}, {"avatar_name": "x" * 32}, "avatar name is 32 bytes in UTF-8; at most 31 fit"),
        ({}, {"avatar_name": "a\udc80"},
         "bvh encode: avatar name 'a\\udc80' cannot be encoded as UTF-8 "
         "(surrogates not allowed: '\\udc80' at index 1)"),
        ({}, {"timecode": 1, "timecode_kind": "wall"}, "a wall-time time code needs a 2.x version"),
        ({"header": "bvh-legacy", "version": (1, 1, 0, 0)}, {},
         "version 1.1.0.0 selects the 1.1 layout, not header 'bvh-legacy'"),
        ({"version": (1, 0, 0, 0)}, {},
         "version 1.0.0.0 selects the legacy layout, not header 'bvh'"),
    ],
)
def test_encode_rejects(kwargs, pose_kw, message):
    with pytest.raises(ValueError) as info:
        bvh.encode(make_pose(**pose_kw), **kwargs)
    assert str(info.value) == message
    assert type(info.value) is ValueError


def test_encode_rejects_unknown_version_and_non_finite():
    with pytest.raises(UnknownVersion):
        bvh.encode(make_pose(), version=(3, 0, 0, 0))
    euler = make_pose().euler.copy()
    euler[4, 1] = np.nan
    with pytest.raises(ValueError, match="pose value 16 of the payload is nan"):
        bvh.encode(make_pose(euler=euler), with_disp=False)
    (decoded,) = bvh.decode(bvh.encode(make_pose(), with_disp=False))
    with pytest.raises(ValueError, match="encode with with_disp=False"):
        bvh.encode(decoded)
    assert bvh.encode(decoded, with_disp=False) == bvh.encode(make_pose(), with_disp=False)


def test_encode_version_none_keeps_the_pose_version_when_it_fits():
    pose = make_pose(version=(2, 1, 0, 4))
    assert bvh.encode(pose)[2:6] == bytes([4, 0, 1, 2])
    assert bvh.encode(pose, header="bvh-legacy")[2:6] == bytes([0, 0, 0, 1])
    assert bvh.encode(make_pose(), header="bvh")[2:6] == bytes([1, 0, 1, 1])


# --- round trips ----------------------------------------------------------------------------

@st.composite
def arrays(draw, shape):
    """float32 arrays from a seed (drawing each float through hypothesis is far too slow)."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    scale = draw(st.sampled_from([1e-30, 1e-3, 1.0, 180.0, 1e6, 1e15]))
    values = (rng.standard_normal(shape) * scale).astype(np.float32)
    if draw(st.booleans()):
        flat = values.reshape(-1)
        flat[rng.integers(0, flat.size, 3)] = draw(st.sampled_from([-0.0, 0.0, 1e-45, -1e-40]))
    return values


rigid_bodies = st.lists(
    st.builds(
        bvh.RigidBody,
        st.integers(-(2**31), 2**31 - 1), st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1),
        st.integers(-(2**31), 2**31 - 1), arrays((3,)), arrays((4,)),
    ),
    max_size=3,
)


@st.composite
def groundings(draw):
    m = draw(st.integers(0, 2))
    records = np.zeros(m, bvh.GROUNDING_DTYPE)
    for r in records:
        r["joint_tag"] = draw(st.integers(0, 2**32 - 1))
        r["lowest_index"] = draw(st.integers(0, 2**32 - 1))
        r["values"] = draw(arrays((30,)))
    tags = tuple(draw(st.lists(st.integers(0, 2**32 - 1), max_size=4)))
    return bvh.Grounding(records, tags)


@settings(deadline=None, max_examples=60)
@given(
    order=st.sampled_from(quat.ROTATION_ORDERS),
    header=st.sampled_from(["bvh", "bvh-legacy", "2.x"]),
    with_disp=st.booleans(),
    with_reference=st.booleans(),
    translation=arrays((59, 3)),
    euler=arrays((59, 3)),
    reference=arrays((6,)),
    avatar=st.integers(0, 2**32 - 1),
    name=st.text(st.characters(codec="utf-8", exclude_characters="\0"), max_size=10).filter(
        lambda s: len(s.encode()) <= 31
    ),
    frame=st.integers(0, 2**32 - 1),
    timecode=st.integers(0, 2**32 - 1),
    wall=st.booleans(),
    bodies=rigid_bodies,
    grounding=st.one_of(st.none(), groundings()),
)
def test_round_trip(order, header, with_disp, with_reference, translation, euler, reference,
                    avatar, name, frame, timecode, wall, bodies, grounding):
    trailer = header == "2.x"
    pose = bvh.Pose(
        avatar_index=avatar, avatar_name=name, frame_index=frame, translation=translation,
        euler=euler, rotation_order=order, timecode=timecode if header != "bvh-legacy" else 0,
        timecode_kind=("wall" if wall and trailer else "smpte") if timecode else None,
        reference=reference, rigid_bodies=bodies if trailer else [],
        grounding=grounding if trailer else None,
    )
    data = bvh.encode(
        pose, header="bvh-legacy" if header == "bvh-legacy" else "bvh", with_disp=with_disp,
        with_reference=with_reference, version=bvh.DEFAULT_TRAILER_VERSION if trailer else None,
    )
    assert bvh.frame_length(data) == len(data)
    if trailer:  # the length is known only once the whole trailer is held
        assert bvh.frame_length(data[: len(data) - 1]) is None
    else:  # the header alone says it
        assert bvh.frame_length(data[:64]) == len(data)
    (back,) = bvh.decode(data + b"", rotation_order=order)
    assert back.avatar_index == avatar and back.avatar_name == name
    assert np.array_equal(back.euler, euler)
    assert np.array_equal(back.translation[0], translation[0])
    if with_disp:
        assert np.array_equal(back.translation, translation)
    else:
        assert np.isnan(back.translation[1:]).all()
    assert (back.reference is not None) == with_reference
    if with_reference:
        assert np.array_equal(back.reference, reference)
    if header == "bvh-legacy":
        assert back.frame_index is None and back.timecode == 0 and back.timecode_kind is None
    else:
        assert back.frame_index == frame
        assert back.timecode == pose.timecode and back.timecode_kind == pose.timecode_kind
    assert back.rigid_bodies == pose.rigid_bodies
    assert back.grounding == pose.grounding
    assert back.rotation_order == order
    # Re-encoding the decoded pose gives the same bytes.
    assert bvh.encode(back, header="bvh-legacy" if header == "bvh-legacy" else "bvh",
                      with_disp=with_disp, with_reference=with_reference) == data


@settings(deadline=None, max_examples=300)
@given(st.binary(max_size=2000), st.integers(0, 1600))
def test_mutated_packets_give_poses_or_typed_errors(noise, cut):
    base = bytearray(GOOD_2X + struct.pack("<III", 0, 0, 0))
    for i, b in enumerate(noise[:64]):
        base[(i * 37) % len(base)] ^= b
    for data in (bytes(base), bytes(base[:cut]), noise, b"\xff\xdd" + noise):
        try:
            n = bvh.frame_length(data)
            poses = bvh.decode(data)
        except DecodeError:
            continue
        assert n is not None and all(isinstance(p, bvh.Pose) for p in poses)

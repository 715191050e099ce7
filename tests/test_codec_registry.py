"""The codec registry: one Codec per format, the same keywords everywhere, and every format
lookup (framer, packetiser, skeleton default, CLI choices) answered by it."""

from __future__ import annotations

import argparse
import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from mocapstream import skeleton as skeleton_mod
from mocapstream.codecs import FORMATS, Codec, Framer, bvh, bvh_string, calc
from mocapstream.codecs.bvh_convert import frames_to_pose_array, frames_to_poses
from mocapstream.codecs.errors import BadLostWord, NonFiniteValue
from mocapstream.codecs.framer import START_TOKENS, formats_starting
from mocapstream.codecs.registry import DECODE_OPTIONS, ENCODE_OPTIONS, register
from mocapstream.record import FRAME_DTYPE
from mocapstream.replay.packets import BVH_FORMATS, Packetizer
from mocapstream.skeleton import AXIS_STUDIO, LEGACY, for_format
from mocapstream.synth import generate

SRC = Path(__file__).resolve().parents[1] / "src" / "mocapstream"


def _records_for(codec: Codec, n: int = 3) -> np.ndarray:
    frames = generate(n, 60.0, seed=4, skeleton=codec.skeleton())
    frames["frame"] = 100 + np.arange(n)
    frames["avatar"] = 2
    if not codec.poses:
        return frames
    poses = frames_to_pose_array(frames, skeleton=codec.skeleton())
    if not codec.numbered:
        poses["frame"] = -1
    return poses


def test_registry_holds_the_five_formats_with_their_facts():
    assert list(FORMATS) == ["calc", "calc-legacy", "bvh", "bvh-legacy", "bvh-string"]
    facts = {n: (c.start_token, c.poses, c.numbered, c.default_skeleton, c.text)
             for n, c in FORMATS.items()}
    assert facts == {
        "calc": (b"\xcf\xdc", False, True, "axis-studio", False),
        "calc-legacy": (b"\xff\x88", False, True, "legacy", False),
        "bvh": (b"\xff\xdd", True, True, "axis-studio", False),
        "bvh-legacy": (b"\xff\xdd", True, False, "legacy", False),
        "bvh-string": (b"", True, False, "legacy", True),
    }
    for c in FORMATS.values():
        assert c.dtype == (bvh.POSE_DTYPE if c.poses else FRAME_DTYPE)
        assert c.options[: len(ENCODE_OPTIONS)] == ENCODE_OPTIONS
    assert FORMATS["calc"].batched and not any(c.batched for n, c in FORMATS.items()
                                               if n != "calc")
    with pytest.raises(dataclasses.FrozenInstanceError):
        FORMATS["calc"].name = "x"  # type: ignore[misc]


@pytest.mark.parametrize("name", list(FORMATS))
def test_uniform_round_trip_with_the_same_keywords(name):
    codec = FORMATS[name]
    records = _records_for(codec)
    common = {"skeleton": None, "rotation_order": "YXZ", "allow_nonfinite": False}
    packets = codec.encode_batch(records, avatar_name="Chan", **common)
    assert len(packets) == len(records)
    data = codec.encode(records, avatar_name="Chan", **common)
    assert data == b"".join(packets)
    got, names = codec.decode_named(data, **common)
    assert got.dtype == codec.dtype and len(got) == len(records)
    assert names == {2: "Chan"}
    assert got["avatar"].tolist() == [2, 2, 2]
    assert got["frame"].tolist() == ([100, 101, 102] if codec.numbered else [-1, -1, -1])
    if codec.poses:
        np.testing.assert_allclose(got["euler"], records["euler"], atol=1e-3)
        assert np.isfinite(got["quat"]).all()
    else:
        np.testing.assert_array_equal(got["bone_quat"][:, :, :], records["bone_quat"])
    out = np.zeros(5, codec.dtype)
    assert codec.decode_into(data, out, recv_mono_ns=7, recv_wall_ns=9, **common) == 3
    assert out["recv_mono_ns"].tolist() == [7, 7, 7, 0, 0]
    assert out["recv_wall_ns"].tolist() == [9, 9, 9, 0, 0]
    assert codec.decode(data).tobytes() == got.tobytes()
    if not codec.text:
        assert codec.frame_length(data, 0) == len(packets[0])
    with pytest.raises(ValueError):
        codec.decode_into(data, np.zeros(2, codec.dtype))


@pytest.mark.parametrize("name", list(FORMATS))
def test_unknown_keyword_is_a_type_error_naming_the_codec(name):
    codec = FORMATS[name]
    with pytest.raises(TypeError, match=f"{re.escape(name)} encode takes no bogus"):
        codec.encode_batch(_records_for(codec, 1), bogus=1)
    with pytest.raises(TypeError):
        codec.decode(b"", bogus=1)  # type: ignore[call-arg]
    assert DECODE_OPTIONS == ("skeleton", "rotation_order", "allow_nonfinite")


def test_text_format_has_no_frame_length():
    with pytest.raises(TypeError, match="no frame_length"):
        FORMATS["bvh-string"].frame_length  # noqa: B018


def test_bvh_array_encode_is_byte_exact_to_pose_encode():
    frames = generate(4, 60.0, seed=2)
    frames["frame"] = [0, 5, 2**32 + 3, 9]
    for disp in (True, False):
        poses = frames_to_poses(frames, with_disp=disp, avatar_name="Av")
        arr = bvh.poses_to_array(poses)
        for header in bvh.HEADERS:
            want = [bvh.encode(p, header=header, with_disp=disp) for p in poses]
            assert bvh.encode_array(arr, header=header, avatar_name="Av") == want
        want = [bvh_string.encode(p, with_disp=disp) for p in poses]
        assert bvh_string.encode_records(arr, avatar_name="Av") == want
    # 2.x with a wall-time time code: flag bit 31 and an empty trailer, as encode writes them
    arr = bvh.poses_to_array(frames_to_poses(frames[:1]))
    arr["timecode"], arr["timecode_kind"] = 12345, bvh.TIMECODE_WALL
    got = bvh.encode_array(arr, version=(2, 1, 0, 4))
    want = bvh.encode(bvh.Pose.from_row(arr[0]), version=(2, 1, 0, 4))
    assert got == [want]
    assert bvh.decode(got[0])[0].timecode_kind == "wall"
    with pytest.raises(ValueError, match=r"2\.x"):
        bvh.encode_array(arr)


def test_pose_from_row_is_a_view_of_one_pose_array_element():
    frames = generate(2, 60.0, seed=3)
    arr = frames_to_pose_array(frames)
    pose = bvh.Pose.from_row(arr[1], avatar_name="A")
    assert pose.frame_index == int(frames["frame"][1]) and pose.avatar_name == "A"
    np.testing.assert_array_equal(pose.euler, arr["euler"][1])
    np.testing.assert_allclose(pose.quat, arr["quat"][1])
    assert pose.with_disp
    arr["frame"] = -1
    assert bvh.Pose.from_row(arr[0]).frame_index is None


def test_calc_decode_into_full_frame_goes_through_the_batched_decode():
    frames = generate(1, 60.0, seed=5)
    packet = calc.encode(frames[0])
    out = np.zeros(1, FRAME_DTYPE)
    assert calc.decode_into(packet, out, recv_mono_ns=11, recv_wall_ns=12) == 1
    want = frames.copy()
    want["recv_mono_ns"], want["recv_wall_ns"] = 11, 12
    for name in FRAME_DTYPE.names:
        np.testing.assert_array_equal(out[name], want[name])
    # float32 Lost words decode the same; a bad one keeps its exact error
    f32 = calc.encode(frames[0], lost_as="f32")
    out2 = np.zeros(3, FRAME_DTYPE)
    calc.decode_into(f32, out2)
    np.testing.assert_array_equal(out2["lost"][0], frames["lost"][0])
    assert (out2["lost"][1:] == 0).all()  # only the first slot is written
    bad = bytearray(packet)
    bad[64:68] = b"\x07\x00\x00\x00"  # segment 0's Lost word
    with pytest.raises(BadLostWord, match="segment 0"):
        calc.decode_into(bytes(bad), out)
    nan = frames.copy()
    nan["bone_quat"][0, 3, 1] = np.nan
    packet = calc.encode(nan[0], allow_nonfinite=True)
    with pytest.raises(NonFiniteValue, match=r"segment 3 .*bone_quat"):
        calc.decode_into(packet, out)
    assert calc.decode_into(packet, out, allow_nonfinite=True) == 1
    assert np.isnan(out["bone_quat"][0, 3, 1])


def test_framer_and_lookups_come_from_the_registry():
    assert START_TOKENS == {n: c.start_token for n, c in FORMATS.items() if not c.text}
    assert formats_starting(b"\xff\xdd\x00") == ["bvh", "bvh-legacy"]
    assert formats_starting(b"0 Chan 1.0 2.0") == ["bvh-string"]
    assert BVH_FORMATS == ("bvh", "bvh-legacy", "bvh-string")
    assert set(skeleton_mod.LEGACY_FORMATS) == {"calc-legacy", "bvh-legacy", "bvh-string"}
    for name, codec in FORMATS.items():
        assert for_format(name) is codec.skeleton()
    assert for_format("bvh-legacy") is LEGACY and for_format("calc") is AXIS_STUDIO


def test_adding_a_format_is_one_registry_entry():
    # a format that reuses the calc module under another name: the framer, the skeleton
    # default, the packetiser and the CLI's choices know it without any other change
    extra = Codec("calc-twin", "calc", b"\xcf\xdc", poses=False, numbered=True,
                  default_skeleton="legacy", description="test twin of calc")
    register(extra)
    try:
        frames = generate(2, 60.0, seed=6)
        packets = Packetizer("calc-twin").records(frames)
        assert Framer("calc-twin").feed(b"".join(packets)) == packets
        assert for_format("calc-twin") is LEGACY
        assert "calc-twin" in formats_starting(packets[0][:4])
        from mocapstream.cli import listen

        parser = argparse.ArgumentParser()
        listen.add_arguments(parser)
        assert parser.parse_args(["--format", "calc-twin"]).format == "calc-twin"
        with pytest.raises(ValueError, match="already registered"):
            register(extra)
    finally:
        del FORMATS["calc-twin"]


def test_codecs_package_cites_only_its_own_docs():
    # comments and docstrings must stand alone: no seed file or reference notes a clone lacks
    for path in [*(SRC / "codecs").glob("*.py"), SRC / "quat.py", SRC / "replay" / "packets.py"]:
        text = path.read_text(encoding="utf-8")
        assert "WIRE_FORMATS" not in text and "shared/reference" not in text, path

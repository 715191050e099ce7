"""BVH string frames: golden text written by hand, names with spaces, bad text, round trips."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream import quat
from mocapstream.codecs import bvh, bvh_string
from mocapstream.codecs.errors import BadText, DecodeError, NonFiniteValue, Oversized


def values_text(n: int, start: float = 0.0, step: float = 0.5) -> tuple[list[float], str]:
    values = [start + step * i for i in range(n)]
    return values, " ".join(f"{v:.6f}" for v in values)


def test_golden_with_disp():
    values, text = values_text(354, -50.0)
    (pose,) = bvh_string.decode(f"0 Avatar00 {text} ||")
    assert (pose.avatar_index, pose.avatar_name, pose.frame_index) == (0, "Avatar00", None)
    assert pose.with_disp is True and pose.reference is None and pose.timecode == 0
    joints = np.array(values, np.float32).reshape(59, 6)
    assert np.array_equal(pose.translation, joints[:, :3])
    assert np.array_equal(pose.euler, joints[:, 3:])
    assert pose.translation[0].tolist() == [-50.0, -49.5, -49.0]
    assert pose.euler[0].tolist() == [-48.5, -48.0, -47.5]


def test_golden_without_disp_bytes_crlf_and_no_delimiter():
    _, text = values_text(180, 1.0, 1.0)
    (pose,) = bvh_string.decode(f"12 Bob {text}\r\n".encode(), rotation_order="ZXY")
    assert pose.avatar_index == 12 and pose.with_disp is False
    assert pose.translation[0].tolist() == [1.0, 2.0, 3.0]
    assert np.isnan(pose.translation[1:]).all()
    assert pose.euler[0].tolist() == [4.0, 5.0, 6.0] and pose.euler[58].tolist() == [178, 179, 180]
    np.testing.assert_allclose(pose.quat, quat.from_euler(pose.euler.astype(float), "ZXY"),
                               atol=2e-7)


def test_golden_with_reference():
    values, text = values_text(360)
    (pose,) = bvh_string.decode(f"1 R {text} ||")
    assert pose.reference.tolist() == values[:6]
    assert pose.translation[0].tolist() == values[6:9]
    values, text = values_text(186)
    (pose,) = bvh_string.decode(f"1 R {text} ||", with_disp=False)
    assert pose.reference.tolist() == values[:6] and pose.euler[0].tolist() == values[9:12]


def test_several_frames_and_tcp_delimiters():
    _, a = values_text(354)
    _, b = values_text(180)
    poses = bvh_string.decode(f"0 A {a} ||1 B {b} ||\n")
    assert [(p.avatar_index, p.avatar_name, p.with_disp) for p in poses] == [
        (0, "A", True), (1, "B", False)
    ]


def test_names_with_spaces_and_empty_names():
    _, text = values_text(354)
    (pose,) = bvh_string.decode(f"3 My  Avatar 2 {text} ||")
    assert pose.avatar_name == "My Avatar 2"
    (pose,) = bvh_string.decode(f"3 {text} ||")
    assert pose.avatar_name == ""
    # Seven name tokens before 180 values: not 186 values with a one-token name.
    _, text = values_text(180)
    (pose,) = bvh_string.decode(f"3 a b c d e f g {text} ||")
    assert pose.avatar_name == "a b c d e f g" and pose.reference is None


def test_encode_golden_text():
    values, _ = values_text(354, -1.0, 0.25)
    joints = np.array(values, np.float32).reshape(59, 6)
    pose = bvh.Pose(5, "Av 1", 9, joints[:, :3], joints[:, 3:])
    expected = "5 Av 1 " + " ".join(f"{v:.6f}" for v in values) + " ||"
    assert bvh_string.encode(pose, decimals=6) == expected.encode()
    exact = bvh_string.encode(pose)
    assert exact.startswith(b"5 Av 1 -1.0 -0.75 -0.5 -0.25 0.0 0.25 0.5 ")
    no_disp = bvh_string.encode(pose, with_disp=False, decimals=1)
    assert no_disp.split()[3:6] == [b"-1.0", b"-0.8", b"-0.5"]  # Hips translation
    assert len(no_disp.split()) == 2 + 1 + 180 + 1
    assert bvh_string.encode(bvh.Pose(0, "", None, joints[:, :3], joints[:, 3:]))[:4] == b"0 -1"


@pytest.mark.parametrize(
    ("text", "error", "message"),
    [
        ("", BadText, "BVH string frame is empty"),
        ("  ||  ||", BadText, "BVH string frame is empty"),
        ("x Name 1 2 3 ||", BadText, "BVH string avatar index 'x' is not an integer"),
        ("-1 Name 1 ||", BadText, "BVH string avatar index -1 is out of range"),
        ("0 Name 1 2 3 ||", BadText,
         "BVH string has 4 tokens after the avatar index; expected a name and 180/186/354/360 "
         "numbers"),
        ("0 N " + " ".join(["1"] * 353) + " x ||", BadText,
         "BVH string has 355 tokens after the avatar index; expected a name and "
         "180/186/354/360 numbers"),
        ("0 N " + " ".join(["1"] * 10) + " nan " + " ".join(["1"] * 343), NonFiniteValue,
         "BVH string value 10 is nan"),
        ("0 N " + " ".join(["inf"] * 180), NonFiniteValue, "BVH string value 0 is inf"),
        (b"0 N \xff\xfe 1", BadText, "BVH string is not UTF-8 (byte 4)"),
        ("0 N " + "1 " * 20000, Oversized,
         "BVH string frame of 40004 characters exceeds 16384"),
    ],
)
def test_bad_text(text, error, message):
    with pytest.raises(error) as info:
        bvh_string.decode(text)
    assert str(info.value) == message
    assert isinstance(info.value, DecodeError)


def test_with_disp_restricts_the_counts():
    _, text = values_text(354)
    with pytest.raises(BadText, match="expected a name and 180/186 numbers"):
        bvh_string.decode(f"0 A {text}", with_disp=False)


def test_encode_rejects_names_that_break_framing():
    pose = bvh.Pose(0, "a||b", None, np.zeros((59, 3), np.float32), np.zeros((59, 3), np.float32))
    with pytest.raises(ValueError, match="cannot hold"):
        bvh_string.encode(pose)


def test_names_without_utf8_form():
    pose = bvh.Pose(0, "\ud800", None, np.zeros((59, 3), np.float32),
                    np.zeros((59, 3), np.float32))
    with pytest.raises(ValueError, match=r"bvh-string encode: avatar name .* cannot be encoded "
                       r"as UTF-8") as info:
        bvh_string.encode(pose)
    assert type(info.value) is ValueError
    with pytest.raises(BadText, match=r"BVH string has no UTF-8 form \(index 2\)"):
        bvh_string.decode("0 \ud800 " + " ".join(["1"] * 180) + " ||")


@settings(deadline=None, max_examples=40)
@given(
    seed=st.integers(0, 2**32 - 1),
    scale=st.sampled_from([1e-20, 1e-3, 1.0, 180.0, 1e8]),
    with_disp=st.booleans(),
    with_reference=st.booleans(),
    order=st.sampled_from(quat.ROTATION_ORDERS),
    avatar=st.integers(0, 2**32 - 1),
    name=st.text(
        st.characters(codec="utf-8", exclude_categories=("Z", "C"), exclude_characters="|"),
        max_size=8,
    ),
)
def test_round_trip_exact(seed, scale, with_disp, with_reference, order, avatar, name):
    rng = np.random.default_rng(seed)
    t = (rng.standard_normal((59, 3)) * scale).astype(np.float32)
    e = (rng.standard_normal((59, 3)) * scale).astype(np.float32)
    ref = (rng.standard_normal(6) * scale).astype(np.float32)
    pose = bvh.Pose(avatar, name, None, t, e, rotation_order=order, reference=ref)
    text = bvh_string.encode(pose, with_disp, with_reference=with_reference)
    (back,) = bvh_string.decode(text, rotation_order=order)
    assert back.avatar_index == avatar and back.avatar_name == name
    assert back.with_disp == with_disp and back.rotation_order == order
    assert np.array_equal(back.euler, e)
    assert np.array_equal(back.translation if with_disp else back.translation[:1],
                          t if with_disp else t[:1])
    assert (back.reference is not None) == with_reference
    if with_reference:
        assert np.array_equal(back.reference, ref)
    # The same values as the binary codec.
    (binary,) = bvh.decode(bvh.encode(pose, with_disp=with_disp, with_reference=with_reference))
    assert np.array_equal(binary.euler, back.euler)


@settings(deadline=None, max_examples=200)
@given(st.binary(max_size=3000))
def test_random_bytes_give_poses_or_typed_errors(data):
    try:
        poses = bvh_string.decode(data)
    except DecodeError:
        return
    assert all(isinstance(p, bvh.Pose) for p in poses)


@pytest.mark.parametrize("token", ["1e40", "1_0", "\u0661", "0x10"])
def test_numbers_beyond_float32_or_outside_ascii_bvh_are_bad_text(token: str) -> None:
    text = "0 N " + " ".join(["1"] * 10 + [token] + ["1"] * 169)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy overflow warning on the way to the error
        with pytest.raises(BadText):
            bvh_string.decode(text.encode())

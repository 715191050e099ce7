"""The msgpack envelope: round trips, version errors naming both versions, bounded unpacking."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream.record import FRAME_DTYPE, empty_frames
from mocapstream.zmq import EnvelopeVersionError, MalformedEnvelope, pack, topic, unpack
from mocapstream.zmq import envelope as env


def frames(n: int, avatar: int = 3, start: int = 100) -> np.ndarray:
    rng = np.random.default_rng(n)
    f = empty_frames(n)
    f["frame"] = np.arange(start, start + n)
    f["avatar"] = avatar
    f["recv_mono_ns"] = 10 + np.arange(n)
    f["recv_wall_ns"] = 1_700_000_000_000_000_000 + np.arange(n)
    f["lost"] = rng.integers(0, 2, (n, 59))
    f["bone_quat"] = rng.standard_normal((n, 59, 4))
    f["joint_posi"][:, 0] = np.nan
    return f


@settings(deadline=None, max_examples=25)
@given(n=st.integers(1, env.MAX_FRAMES_PER_MESSAGE), avatar=st.integers(0, 2**32 - 1))
def test_round_trip_is_bit_exact(n: int, avatar: int) -> None:
    f = frames(n, avatar=avatar)
    e = unpack(pack(f, name="Alice", pub=7, seq=42))
    assert e.avatar == avatar and e.name == "Alice" and e.pub == 7 and e.seq == 42
    assert e.frames.dtype == FRAME_DTYPE
    assert e.frames.tobytes() == f.tobytes()  # NaNs included, bit for bit
    assert e.frames.flags.writeable


def test_payload_is_raw_bytes_not_float_lists() -> None:
    f = frames(1)
    payload = pack(f)
    assert len(payload) < FRAME_DTYPE.itemsize + 600
    obj = msgpack.unpackb(payload)
    assert obj["v"] == env.FORMAT_VERSION and obj["frame"] == 100 and obj["n"] == 1
    assert isinstance(obj["data"], bytes) and len(obj["data"]) == FRAME_DTYPE.itemsize
    # the descr lets a non-numpy consumer decode the record
    assert '"bone_quat"' in obj["dtype"]


def test_topics_do_not_prefix_each_other() -> None:
    assert topic(1) == b"avatar.1."
    assert not topic(10).startswith(topic(1))


def _raw(**fields: object) -> bytes:
    base = msgpack.unpackb(pack(frames(1)))
    base.update(fields)
    return msgpack.packb(base, use_bin_type=True)


def test_unknown_version_names_both_versions() -> None:
    with pytest.raises(EnvelopeVersionError) as info:
        unpack(_raw(v=99))
    text = str(info.value)
    assert "99" in text and str(env.FORMAT_VERSION) in text
    assert info.value.got == 99 and info.value.supported == env.FORMAT_VERSION


@pytest.mark.parametrize(
    ("payload", "kind"),
    [
        (b"\xc1garbage", "not-msgpack"),
        (msgpack.packb([1, 2, 3]), "not-a-map"),
        (msgpack.packb({"x": 1}), "missing-field"),
        (_raw(data=b"\x00" * 100), "bad-length"),
        (_raw(n=0), "bad-field"),
        (_raw(n=10**9), "bad-field"),
        (_raw(avatar=-1), "bad-field"),
        (_raw(avatar=5), "bad-field"),  # records say avatar 3
        (_raw(data="text"), "bad-field"),
        (_raw(dtype='[["x", "<f8"]]'), "bad-dtype"),
        (_raw(dtype="[" * 2000 + "]" * 2000), "bad-dtype"),  # json.loads would recurse
        # same names and size, other layout: the raw bytes would be misread
        (_raw(dtype=env.DTYPE_DESCR.replace("<i8", ">i8")), "bad-dtype"),
        (_raw(name="x" * 1000), "bad-field"),
    ],
)
def test_malformed_messages_are_typed(payload: bytes, kind: str) -> None:
    with pytest.raises(MalformedEnvelope) as info:
        unpack(payload)
    assert info.value.kind == kind


def test_limits_refuse_huge_containers_before_allocating() -> None:
    # A map header that claims 2**31 entries, an array of 10**6, a 100 MB bin header: all refused
    # by msgpack's limits (cheap), not parsed.
    for payload in (
        b"\xdf\x80\x00\x00\x00",
        msgpack.packb({"v": 1, "x": list(range(10**5))}),
        b"\xc6\x06\x00\x00\x00" + b"\x00" * 16,
        msgpack.packb({"v": 1, "name": "x" * 10**5}),
    ):
        with pytest.raises(MalformedEnvelope):
            unpack(payload)
    too_big = b"\x00" * (env.MAX_MESSAGE_BYTES + 1)
    with pytest.raises(MalformedEnvelope) as info:
        unpack(too_big)
    assert info.value.kind == "oversized"


def test_pack_refuses_wrong_input() -> None:
    with pytest.raises(TypeError):
        pack(np.zeros(3))
    with pytest.raises(ValueError):
        pack(frames(env.MAX_FRAMES_PER_MESSAGE + 1))

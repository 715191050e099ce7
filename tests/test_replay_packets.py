"""Packets are the codecs' own bytes: the batch Calc encoder against ``calc.encode``."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream.codecs import calc
from mocapstream.record import FLOAT_FIELDS
from mocapstream.replay.packets import Packetizer, calc_masks, encode_calc_batch
from mocapstream.synth import generate


@settings(max_examples=25)
@given(
    n=st.integers(1, 12),
    seed=st.integers(0, 1000),
    holes=st.lists(st.tuples(st.integers(0, 11), st.sampled_from(("lost", *FLOAT_FIELDS))),
                   max_size=6),
    frame0=st.integers(0, 2**33),
    avatar=st.integers(0, 2**32 - 1),
    name=st.sampled_from(["", "Chan", "performer-é", "x" * 40]),
)
def test_batch_encoder_is_byte_exact_to_calc_encode(n, seed, holes, frame0, avatar, name):
    frames = generate(n, 60.0, seed=seed)
    frames["frame"] = frame0 + np.arange(n)
    frames["avatar"] = avatar
    for i, field in holes:
        if i < n:
            if field == "lost":
                frames["lost"][i, (i * 7) % 59] = 255
            else:
                frames[field][i, (i * 5) % 59, 0] = np.nan
    masks = calc_masks(frames)
    got = encode_calc_batch(frames, masks, name)
    want = [calc.encode(frames[i], field_mask=int(masks[i]), avatar_name=name) for i in range(n)]
    assert got == want


def test_masks_leave_out_absent_fields_only():
    frames = generate(3, 60.0)
    frames["joint_velo"][1] = np.nan
    frames["lost"][2, 0] = 255
    m = calc_masks(frames)
    assert list(m) == [0xFF, 0xFF & ~(1 << 4), 0xFF & ~1]


def test_packetizer_formats():
    frames = generate(2, 60.0)
    for fmt in ("calc", "calc-legacy", "bvh", "bvh-legacy", "bvh-string"):
        packets = Packetizer(fmt).records(frames)
        assert len(packets) == 2 and all(isinstance(p, bytes) for p in packets)
        bad = Packetizer(fmt).corrupt(packets[0])
        assert len(bad) == len(packets[0]) and bad != packets[0]

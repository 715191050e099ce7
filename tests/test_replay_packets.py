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


def test_bvh_file_pose_arrays_go_out_as_its_poses(tmp_path):
    # the replay path's POSE_DTYPE batches give the bytes the older Pose lists gave, for a file
    # with every joint's positions (WithDisp 1) and one with Hips's only (WithDisp 0)
    from mocapstream.capture.bvh_file import read_bvh
    from mocapstream.codecs.bvh import POSE_DTYPE
    from mocapstream.replay.packets import renumber_poses
    from mocapstream.skeleton import AXIS_STUDIO

    from .test_bvh_file import write_bvh, zxy_with_positions

    def hips_only(name: str) -> list[str]:
        rot = ["Zrotation", "Xrotation", "Yrotation"]
        return ["Xposition", "Yposition", "Zposition", *rot] if name == "Hips" else rot

    rng = np.random.default_rng(3)
    for channels, width in ((zxy_with_positions, 59 * 6), (hips_only, 3 + 59 * 3)):
        values = rng.uniform(-90, 90, (6, width)).round(3).astype(np.float32)
        motion = read_bvh(write_bvh(tmp_path / f"m{width}.bvh", AXIS_STUDIO, channels, values))
        arrays = list(motion.pose_arrays(batch_size=4))
        assert [len(a) for a in arrays] == [4, 2] and arrays[0].dtype == POSE_DTYPE
        poses = list(motion.to_poses())
        for fmt in ("bvh", "bvh-legacy", "bvh-string"):
            pk = Packetizer(fmt)
            want = pk.poses(renumber_poses(poses, 3, range(10, 16)))
            got = [p for i, a in enumerate(arrays)
                   for p in pk.poses(renumber_poses(a, 3, range(10 + 4 * i, 10 + 4 * i + len(a))))]
            assert got == want
            # records (FK of the file) reach the same codec through frames_to_pose_array
            frames = np.concatenate(list(motion.to_frames()))
            assert len(pk.records(frames)) == 6

"""Sensor records to BVH Poses through Noitom's tree, and back by forward kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream import quat, synth
from mocapstream.codecs import bvh, bvh_string
from mocapstream.codecs.bvh_convert import frames_to_poses, pose_array_to_frames, poses_to_frames
from mocapstream.record import empty_frames
from mocapstream.skeleton import AXIS_STUDIO, LEGACY

H = math.sqrt(0.5)


def still_frame(skel=AXIS_STUDIO) -> np.ndarray:
    """Every bone at identity; joints on a line 10 cm apart per tree depth."""
    f = empty_frames(1)
    f["bone_quat"] = [0.0, 0.0, 0.0, 1.0]
    for k in range(59):
        f["joint_posi"][0, k] = (0.0, 0.1 * len(skel.path_to_root(k, bvh=True)), 0.0)
    f["frame"], f["avatar"] = 41, 3
    return f


def test_identity_pose_gives_zero_angles_and_offsets_in_cm():
    (pose,) = frames_to_poses(still_frame(), avatar_name="A")
    assert (pose.frame_index, pose.avatar_index, pose.avatar_name) == (41, 3, "A")
    np.testing.assert_allclose(pose.euler, 0.0, atol=1e-5)
    np.testing.assert_allclose(pose.translation[0], [0.0, 10.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(pose.translation[1:], np.tile([0.0, 10.0, 0.0], (58, 1)), atol=1e-4)


def test_parent_relative_rotation_and_translation():
    f = still_frame()
    hips_y90 = [0.0, H, 0.0, H]
    f["bone_quat"][0, :] = hips_y90  # the whole body turned 90 degrees about Y
    f["joint_posi"][0, 0] = (1.0, 1.0, 0.0)
    f["joint_posi"][0, 1] = (1.0, 1.0, -0.1)  # RightUpLeg 10 cm along world -Z
    f["bone_quat"][0, AXIS_STUDIO.index("LeftUpLeg")] = [0.0, 0.0, 0.0, 1.0]  # not turned
    (pose,) = frames_to_poses(f)
    np.testing.assert_allclose(pose.euler[0], [90.0, 0.0, 0.0], atol=1e-4)  # Y X Z
    np.testing.assert_allclose(pose.euler[1:4], 0.0, atol=1e-4)  # nothing moves locally
    np.testing.assert_allclose(pose.euler[4], [-90.0, 0.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(pose.translation[0], [100.0, 100.0, 0.0], atol=1e-4)
    # the body's +X axis points along world -Z after a +90 degree turn about Y
    np.testing.assert_allclose(pose.translation[1], [10.0, 0.0, 0.0], atol=1e-4)


@pytest.mark.parametrize(("skel", "chest"), [(AXIS_STUDIO, "Spine2"), (LEGACY, "Spine3")])
def test_shoulders_use_noitoms_parents_not_the_seed_table(skel, chest):
    f = still_frame(skel)
    turn = quat.from_axis_angle([0.0, 0.0, 1.0], 0.7)
    for name in (chest, "Neck", "RightShoulder", "LeftShoulder"):
        f["bone_quat"][0, skel.index(name)] = turn
    (pose,) = frames_to_poses(f, skeleton=skel)
    for name in ("RightShoulder", "LeftShoulder", "Neck"):
        np.testing.assert_allclose(pose.euler[skel.index(name)], 0.0, atol=1e-4)
    np.testing.assert_allclose(pose.euler[skel.index(chest)], [0.0, 0.0, math.degrees(0.7)],
                               atol=1e-4)
    if skel is AXIS_STUDIO:  # Skeleton.parents (MocapApi's table): shoulders hang from Spine1
        assert skel.parents[skel.index("RightShoulder")] == skel.index("Spine1")


@settings(deadline=None, max_examples=25)
@given(
    seed=st.integers(0, 2**16),
    order=st.sampled_from(quat.ROTATION_ORDERS),
    skel=st.sampled_from([AXIS_STUDIO, LEGACY]),
    header=st.sampled_from(["bvh", "bvh-legacy", "string"]),
)
def test_record_to_bvh_to_record(seed, order, skel, header):
    frames = synth.generate(4, seed=seed, skeleton=skel)
    poses = frames_to_poses(frames, skeleton=skel, rotation_order=order)
    if header == "string":
        decoded = [bvh_string.decode(bvh_string.encode(p), rotation_order=order, skeleton=skel)[0]
                   for p in poses]
    else:
        data = b"".join(bvh.encode(p, header=header) for p in poses)
        decoded = bvh.decode(data, rotation_order=order, skeleton=skel)
    back = poses_to_frames(decoded)
    want_q = quat.canonical(quat.normalize(frames["bone_quat"].astype(np.float64)))
    got_q = quat.canonical(back["bone_quat"].astype(np.float64))
    # equal up to sign; float32 angles through up to 9 joints of the chain
    np.testing.assert_allclose(got_q, want_q, atol=2e-5)
    np.testing.assert_allclose(back["joint_posi"], frames["joint_posi"], atol=5e-5)
    assert back["avatar"].tolist() == frames["avatar"].tolist()
    if header == "bvh-legacy":
        assert (back["frame"] == -1).all()
    else:
        assert back["frame"].tolist() == (frames["frame"].tolist() if header == "bvh" else [-1] * 4)


def test_without_disp_only_hips_translation_travels():
    frames = synth.generate(3, seed=1)
    poses = frames_to_poses(frames, with_disp=False)
    assert all(p.with_disp is False for p in poses)
    assert np.isnan(poses[0].translation[1:]).all()
    decoded = bvh.decode(b"".join(bvh.encode(p, with_disp=False) for p in poses))
    back = poses_to_frames(decoded)
    np.testing.assert_allclose(
        quat.canonical(back["bone_quat"].astype(np.float64)),
        quat.canonical(quat.normalize(frames["bone_quat"].astype(np.float64))), atol=2e-5)
    np.testing.assert_allclose(back["joint_posi"][:, 0], frames["joint_posi"][:, 0], atol=1e-6)
    assert np.isnan(back["joint_posi"][:, 1:]).all()
    assert np.isnan(back["sensor_quat"]).all() and (back["lost"] == 255).all()


def test_empty_and_mixed_inputs():
    assert frames_to_poses(empty_frames(0)) == []
    assert len(poses_to_frames([])) == 0
    a = frames_to_poses(synth.generate(1), rotation_order="XYZ")
    b = frames_to_poses(synth.generate(1), rotation_order="ZYX")
    with pytest.raises(ValueError, match="one skeleton and one rotation order"):
        poses_to_frames(a + b)


@pytest.mark.parametrize(("skel", "order"), [(AXIS_STUDIO, "YXZ"), (LEGACY, "ZXY")])
def test_pose_array_matches_poses(skel, order):
    frames = synth.generate(5, seed=4, skeleton=skel)
    poses = frames_to_poses(frames, skeleton=skel, rotation_order=order)
    poses[2].frame_index = None
    arr = bvh.poses_to_array(poses)
    got = pose_array_to_frames(arr, skeleton=skel, rotation_order=order)
    assert got.tobytes() == poses_to_frames(poses).tobytes()  # same FK, bit for bit
    assert got["frame"].tolist() == [0, 1, -1, 3, 4]
    np.testing.assert_allclose(got["joint_posi"], frames["joint_posi"], atol=1e-5)
    assert len(pose_array_to_frames(arr[:0])) == 0

"""The Foxglove encoders against Foxglove's published schemas (decoded with google.protobuf from
the SDK's FileDescriptorSets), against the SDK's own encoder, and against the record's values
computed here independently."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream.codecs.bvh_convert import frames_to_pose_array
from mocapstream.record import LOST_UNKNOWN
from mocapstream.scene.foxglove import (
    COLOR_LOST,
    COLOR_MEASURED,
    COLOR_UNKNOWN,
    NOITOM_FRAME,
    SCENE_SCHEMA,
    TF_SCHEMA,
    WORLD_FRAME,
    SceneEncoder,
    frame_id,
    log_times_ns,
    skeleton_topic,
    tf_topic,
)
from mocapstream.scene.schemas import schema_data
from mocapstream.skeleton import AXIS_STUDIO, LEGACY
from mocapstream.synth import generate

protobuf = pytest.importorskip("google.protobuf")
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402

T0 = 1_765_000_000_000_000_000


def message_class(name: str):
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data(name))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


TF = message_class(TF_SCHEMA)
SCENE = message_class(SCENE_SCHEMA)


def qmul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def qconj(q):
    return np.array([-q[0], -q[1], -q[2], q[3]])


def qrot(q, v):
    return qmul(qmul(q, np.array([*v, 0.0])), qconj(q))[:3]


def unit(q):
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q)


def vec(m, names="xyz"):
    return np.array([getattr(m, n) for n in names])


@pytest.fixture(scope="module")
def frames():
    fr = generate(120, rate_hz=120.0, seed=3)
    fr["recv_wall_ns"] = T0 + np.arange(120) * 8_333_333 + 123
    fr["lost"][:, :] = 0
    fr["lost"][10:20, 15] = 1  # RightForeArm derived for ten frames
    fr["lost"][30, 0] = LOST_UNKNOWN
    return fr


def test_frame_transforms_are_the_record_through_noitoms_tree(frames):
    msgs = SceneEncoder().encode_frames(frames, log_times_ns(frames, 120.0))
    assert len(msgs) == 120
    names = AXIS_STUDIO.names
    parents = AXIS_STUDIO.bvh_parents
    for i in (0, 15, 119):
        m = TF.FromString(msgs.tf[i])
        assert len(m.transforms) == 60
        world = m.transforms[0]
        assert (world.parent_frame_id, world.child_frame_id) == (WORLD_FRAME, NOITOM_FRAME)
        # +90 degrees about X: Noitom's up (+Y) is Foxglove's up (+Z)
        assert np.allclose(qrot(vec(world.rotation, "xyzw"), [0, 1, 0]), [0, 0, 1])
        for k, t in enumerate(m.transforms[1:]):
            assert t.child_frame_id == frame_id(0, names[k])
            assert (t.timestamp.seconds * 10**9 + t.timestamp.nanos
                    == int(frames["recv_wall_ns"][i]))
            g = unit(frames["bone_quat"][i, k])
            p = frames["joint_posi"][i, k].astype(np.float64)
            if k == 0:
                assert t.parent_frame_id == NOITOM_FRAME
                assert np.allclose(vec(t.translation), p, atol=1e-7)
                assert np.allclose(vec(t.rotation, "xyzw"), g, atol=1e-7)
                continue
            par = parents[k]
            assert t.parent_frame_id == frame_id(0, names[par])
            gp = unit(frames["bone_quat"][i, par])
            pp = frames["joint_posi"][i, par].astype(np.float64)
            assert np.allclose(vec(t.translation), qrot(qconj(gp), p - pp), atol=1e-6)
            assert np.allclose(vec(t.rotation, "xyzw"), qmul(qconj(gp), g), atol=1e-6)


def test_chaining_the_transforms_gives_the_record_back(frames):
    """What a viewer does with the tree: world pose of every joint = the record's."""
    m = TF.FromString(SceneEncoder().encode_frames(frames[:1], log_times_ns(frames[:1], 120.0))
                      .tf[0])
    pose = {NOITOM_FRAME: (np.array([0.0, 0, 0, 1]), np.zeros(3))}
    for t in m.transforms[1:]:
        q0, p0 = pose[t.parent_frame_id]
        pose[t.child_frame_id] = (qmul(q0, vec(t.rotation, "xyzw")),
                                  p0 + qrot(q0, vec(t.translation)))
    for k, name in enumerate(AXIS_STUDIO.names):
        q, p = pose[frame_id(0, name)]
        assert np.allclose(p, frames["joint_posi"][0, k], atol=1e-5)
        assert abs(abs(np.dot(q, unit(frames["bone_quat"][0, k]))) - 1) < 1e-6


def test_scene_update_draws_joints_and_bones_with_lost_in_another_colour(frames):
    msgs = SceneEncoder().encode_frames(frames, log_times_ns(frames, 120.0))
    parents = AXIS_STUDIO.bvh_parents
    for i in (0, 12, 30):
        (entity,) = SCENE.FromString(msgs.skeleton[i]).entities
        assert (entity.id, entity.frame_id) == ("avatar/0/skeleton", NOITOM_FRAME)
        assert entity.timestamp.seconds * 10**9 + entity.timestamp.nanos == int(
            frames["recv_wall_ns"][i])
        assert len(entity.spheres) == 59
        for k, s in enumerate(entity.spheres):
            assert np.allclose(vec(s.pose.position), frames["joint_posi"][i, k], atol=1e-7)
            lost = frames["lost"][i, k]
            want = COLOR_MEASURED if lost == 0 else COLOR_LOST if lost == 1 else COLOR_UNKNOWN
            assert tuple(vec(s.color, "rgba")) == pytest.approx(want)
        (line,) = entity.lines
        assert line.type == 2  # LINE_LIST
        bones = [k for k in range(59) if parents[k] >= 0]
        assert len(line.points) == len(line.colors) == 2 * len(bones)
        for j, k in enumerate(bones):
            a, b = line.points[2 * j], line.points[2 * j + 1]
            assert np.allclose(vec(a), frames["joint_posi"][i, parents[k]], atol=1e-7)
            assert np.allclose(vec(b), frames["joint_posi"][i, k], atol=1e-7)
            lost = frames["lost"][i, parents[k]]  # a bone is its parent segment's
            want = COLOR_MEASURED if lost == 0 else COLOR_LOST if lost == 1 else COLOR_UNKNOWN
            assert tuple(vec(line.colors[2 * j], "rgba")) == pytest.approx(want)
    spheres = SCENE.FromString(msgs.skeleton[12]).entities[0].spheres
    assert tuple(vec(spheres[15].color, "rgba")) == pytest.approx(COLOR_LOST)
    assert tuple(vec(spheres[14].color, "rgba")) == pytest.approx(COLOR_MEASURED)


def test_our_bytes_decode_to_what_the_sdk_encodes(frames):
    """The SDK's own encoder of the same transforms: equal field by field once decoded."""
    fm = pytest.importorskip("foxglove.messages")
    Timestamp = fm.Timestamp

    ours = TF.FromString(SceneEncoder().encode_frames(frames[:1], log_times_ns(frames[:1], 120))
                         .tf[0])
    sdk = TF.FromString(fm.FrameTransforms(transforms=[
        fm.FrameTransform(
            timestamp=Timestamp(t.timestamp.seconds, t.timestamp.nanos),
            parent_frame_id=t.parent_frame_id, child_frame_id=t.child_frame_id,
            translation=fm.Vector3(x=t.translation.x, y=t.translation.y, z=t.translation.z),
            rotation=fm.Quaternion(x=t.rotation.x, y=t.rotation.y, z=t.rotation.z,
                                   w=t.rotation.w),
        ) for t in ours.transforms
    ]).encode())
    assert len(sdk.transforms) == len(ours.transforms) == 60
    for a, b in zip(ours.transforms, sdk.transforms, strict=True):
        assert a.SerializeToString(deterministic=True) == b.SerializeToString(deterministic=True)


def test_bvh_poses_give_the_same_figure_as_their_records(frames):
    """A BVH stream (local rotations, cm) draws the performer where the records put it."""
    poses = frames_to_pose_array(frames[:5], rotation_order="YXZ")
    times = log_times_ns(frames[:5], 120.0)
    from_poses = SceneEncoder().encode_poses(poses, times)
    for i in range(5):
        spheres = SCENE.FromString(from_poses.skeleton[i]).entities[0].spheres
        pos = np.array([vec(s.pose.position) for s in spheres])
        assert np.allclose(pos, frames["joint_posi"][i], atol=2e-4)  # float32 Euler angles
        assert all(tuple(vec(s.color, "rgba")) == pytest.approx(COLOR_UNKNOWN) for s in spheres)


def test_bvh_without_displacement_draws_standard_bones(frames):
    from mocapstream.tpose import bone_offsets

    poses = frames_to_pose_array(frames[:1], with_disp=False)
    msgs = SceneEncoder().encode_poses(poses, log_times_ns(frames[:1], 120.0))
    tr = TF.FromString(msgs.tf[0]).transforms
    offsets = bone_offsets(AXIS_STUDIO, bvh=True)
    assert np.allclose(vec(tr[1].translation), frames["joint_posi"][0, 0], atol=1e-5)
    for k in (1, 15, 30):
        assert np.allclose(vec(tr[1 + k].translation), offsets[k], atol=1e-9)


def test_avatars_and_skeletons_name_their_frames():
    a = generate(3, rate_hz=60.0, seed=1, avatar=0)
    b = generate(3, rate_hz=60.0, seed=2, avatar=4, skeleton=LEGACY)
    msgs = SceneEncoder(LEGACY).encode_frames(np.concatenate((a, b)), np.arange(6) * 10**6)
    assert list(msgs.avatar) == [0, 0, 0, 4, 4, 4]
    topics = [item[0] for item in msgs.items()]
    assert topics[:2] == [tf_topic(0), skeleton_topic(0)]
    assert topics[-2:] == ["/avatar/4/tf", "/avatar/4/skeleton"]
    tr = TF.FromString(msgs.tf[3]).transforms
    assert tr[11].child_frame_id == "avatar/4/Spine3"  # the legacy order's index 10
    assert SCENE.FromString(msgs.skeleton[3]).entities[0].id == "avatar/4/skeleton"


def test_log_times_without_receive_times_come_from_frame_numbers():
    fr = generate(4, rate_hz=50.0, seed=1, start_frame=100)
    fr["recv_wall_ns"] = 0
    assert list(log_times_ns(fr, 50.0, origin_frame=100)) == [0, 20_000_000, 40_000_000,
                                                              60_000_000]
    fr["recv_wall_ns"][2] = T0
    assert log_times_ns(fr, 50.0, origin_frame=100)[2] == T0
    with pytest.raises(ValueError, match="need a rate"):
        log_times_ns(fr, None)
    fr["frame"][0] = -1
    with pytest.raises(ValueError, match="neither"):
        log_times_ns(fr, 50.0, origin_frame=100)


def test_wrong_inputs_are_refused(frames):
    enc = SceneEncoder()
    with pytest.raises(TypeError):
        enc.encode_frames(np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="timestamps"):
        enc.encode_frames(frames[:2], np.zeros(3))
    with pytest.raises(ValueError, match="1970"):
        enc.encode_frames(frames[:1], np.array([-1]))
    assert len(enc.encode_frames(frames[:0], np.zeros(0))) == 0


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 2**62), min_size=1, max_size=20))
def test_timestamps_round_trip_through_the_schema(times):
    """Every timestamp length (seconds and nanos of 1 to 9 varint bytes), several in a batch."""
    fr = generate(len(times), rate_hz=60.0, seed=0, lost_bursts=False)
    msgs = SceneEncoder().encode_frames(fr, np.array(times, dtype=np.int64))
    for t, data, sk in zip(times, msgs.tf, msgs.skeleton, strict=True):
        for stamp in (TF.FromString(data).transforms[7].timestamp,
                      SCENE.FromString(sk).entities[0].timestamp):
            assert stamp.seconds * 10**9 + stamp.nanos == t


def test_the_docs_picture_script_draws_the_decoded_channel(tmp_path):
    """tools/render_foxglove_scene.py (the README's picture) still runs against the encoder."""
    import subprocess
    import sys
    from pathlib import Path

    pytest.importorskip("matplotlib")
    script = Path(__file__).resolve().parents[1] / "tools" / "render_foxglove_scene.py"
    out = tmp_path / "scene.png"
    run = subprocess.run([sys.executable, str(script), "--out", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "frame 300, 5 Lost segments" in run.stdout
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

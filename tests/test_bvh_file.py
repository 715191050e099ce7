"""BVH motion files: the real Axis Neuron take end to end, synthetic files, errors with lines."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from mocapstream.capture.bvh_file import BvhFormatError, read_bvh
from mocapstream.codecs import bvh, bvh_string
from mocapstream.skeleton import AXIS_STUDIO, LEGACY, Skeleton

from .conftest import SHARED

REALDATA = SHARED / "realdata"
TAKE = REALDATA / "axis-neuron-legacy-take.bvh.gz"
needs_take = pytest.mark.skipif(not TAKE.exists(), reason=f"real take not found at {TAKE}")


def reference_values(path: Path) -> tuple[list[str], np.ndarray]:
    """The take's joint names and MOTION values, read with nothing but str.split."""
    with gzip.open(path, "rt", newline="") as f:
        lines = f.read().splitlines()
    names = [ln.split()[1] for ln in lines if ln.strip().split()[:1] in (["ROOT"], ["JOINT"])]
    start = next(i for i, ln in enumerate(lines) if ln.startswith("Frame Time:")) + 1
    rows = [[np.float32(float(t)) for t in ln.split()] for ln in lines[start:] if ln.strip()]
    return names, np.array(rows, dtype=np.float32)


@needs_take
def test_real_take_parses_with_its_own_values():
    motion = read_bvh(TAKE)
    names, values = reference_values(TAKE)
    assert motion.n_frames == 2156 == len(values)
    assert motion.frame_time == 0.008
    assert list(motion.names) == names == list(LEGACY.names)
    assert motion.detect_skeleton() is LEGACY
    assert motion.rotation_order() == "YXZ"
    assert motion.n_channels == 180
    assert motion.channels[0] == ("Xposition", "Yposition", "Zposition", "Yrotation",
                                  "Xrotation", "Zrotation")
    assert motion.offsets[1].tolist() == [-9.25, -1.59, 0.0]
    assert motion.values.dtype == np.float32
    assert np.array_equal(motion.values, values)


@needs_take
@pytest.mark.parametrize("header", ["bvh-legacy", "bvh"])
def test_real_take_through_bvh_binary(header):
    motion = read_bvh(TAKE)
    _, values = reference_values(TAKE)
    poses = list(motion.to_poses(avatar_index=1, avatar_name="Take"))
    assert len(poses) == 2156 and all(p.skeleton == "legacy" for p in poses)
    assert poses[0].with_disp is False  # only Hips carries translation channels
    stream = b"".join(bvh.encode(p, header=header, with_disp=False) for p in poses)
    assert len(stream) == 2156 * (64 + 180 * 4)
    decoded = bvh.decode(stream, rotation_order=motion.rotation_order(), skeleton=LEGACY)
    assert len(decoded) == 2156
    euler = np.stack([p.euler for p in decoded])
    hips = np.stack([p.translation[0] for p in decoded])
    # Exact float32: the file's columns are Hips x y z, then Y X Z per joint in wire order.
    assert np.array_equal(hips, values[:, :3])
    assert np.array_equal(euler.reshape(2156, -1), values[:, 3:])
    frames = [p.frame_index for p in decoded]
    assert frames == ([None] * 2156 if header == "bvh-legacy" else list(range(2156)))
    assert {(p.avatar_index, p.avatar_name) for p in decoded} == {(1, "Take")}
    # decode_into over the whole stream gives the same angles.
    out = np.zeros(2156, bvh.POSE_DTYPE)
    assert bvh.decode_into(stream, out, rotation_order="YXZ") == 2156
    assert np.array_equal(out["euler"], euler)


@needs_take
def test_real_take_with_disp_sends_the_offsets_and_string_frames_agree():
    motion = read_bvh(TAKE, load=False)
    assert motion.values is None
    poses = list(motion.to_poses(skeleton="legacy", batch_size=300))
    pose = poses[100]
    (binary,) = bvh.decode(bvh.encode(pose, with_disp=True), skeleton=LEGACY)
    assert np.array_equal(binary.translation[1:], motion.offsets[1:].astype(np.float32))
    (text,) = bvh_string.decode(bvh_string.encode(pose, with_disp=False), skeleton=LEGACY)
    assert np.array_equal(text.euler, binary.euler)
    (text6,) = bvh_string.decode(bvh_string.encode(pose, with_disp=False, decimals=6))
    assert np.array_equal(text6.euler, binary.euler)  # the file's own precision


# --- synthetic files ------------------------------------------------------------------------


def write_bvh(path: Path, skel: Skeleton, channels, values: np.ndarray, *, frame_time=0.01,
              newline="\n", gz=False, frames=None, motion_lines=None) -> Path:
    """A BVH file for ``skel`` (Noitom's tree); ``channels(name) -> list[str]``."""
    lines = ["HIERARCHY"]

    def emit(i: int, depth: int) -> None:
        pad = "  " * depth
        lines.append(f"{pad}{'ROOT' if i == 0 else 'JOINT'} {skel.names[i]}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {i * 0.5:.3f} {-i:.3f} 1.000")
        ch = channels(skel.names[i])
        lines.append(f"{pad}  CHANNELS {len(ch)} {' '.join(ch)}  ")
        kids = skel.children(i, bvh=True)
        for k in kids:
            emit(k, depth + 1)
        if not kids:
            lines.extend([pad + "  End Site", pad + "  {", pad + "    OFFSET 0 0 1", pad + "  }"])
        lines.append(pad + "}")

    emit(0, 0)
    lines += ["MOTION", f"Frames: {len(values) if frames is None else frames}",
              f"Frame Time: {frame_time}"]
    if motion_lines is None:
        motion_lines = [" ".join(f"{v:.6f}" for v in row) + " " for row in values]
    lines += motion_lines
    text = newline.join(lines) + newline
    if gz:
        path.write_bytes(gzip.compress(text.encode()))
    else:
        path.write_bytes(text.encode())
    return path


def zxy_with_positions(name: str) -> list[str]:
    return ["Zrotation", "Xrotation", "Yrotation", "Zposition", "Xposition", "Yposition"]


@pytest.mark.parametrize("gz", [False, True])
def test_any_channel_order_and_per_joint_positions(tmp_path, gz):
    rng = np.random.default_rng(1)
    values = rng.uniform(-90, 90, (5, 59 * 6)).round(3).astype(np.float32)
    path = write_bvh(tmp_path / ("a.bvh.gz" if gz else "a.bvh"), AXIS_STUDIO, zxy_with_positions,
                     values, newline="\r\n", gz=gz)
    motion = read_bvh(path)
    assert motion.detect_skeleton() is AXIS_STUDIO and motion.rotation_order() == "ZXY"
    poses = list(motion.to_poses(avatar_index=4))
    assert len(poses) == 5 and poses[0].with_disp is True and poses[0].rotation_order == "ZXY"
    cols = values.reshape(5, 59, 6)
    for f, pose in enumerate(poses):
        assert pose.frame_index == f and pose.avatar_index == 4
        assert np.array_equal(pose.euler, cols[f, :, :3])  # Z X Y as in the file
        # positions were written Z X Y: the wire wants x, y, z
        assert np.array_equal(pose.translation, cols[f, :, [4, 5, 3]].T)
    (decoded,) = bvh.decode(bvh.encode(poses[2]), rotation_order="ZXY")
    assert np.array_equal(decoded.euler, cols[2, :, :3])


def test_partial_rotation_channels_and_streaming(tmp_path):
    def channels(name: str) -> list[str]:
        if name == "Hips":
            return ["Xposition", "Yposition", "Zposition", "Yrotation", "Xrotation", "Zrotation"]
        if name.endswith(("2", "3")) and "Hand" in name:
            return ["Zrotation"]  # finger hinges with one angle
        return ["Yrotation", "Xrotation", "Zrotation"]

    n_ch = sum(len(channels(n)) for n in AXIS_STUDIO.names)
    values = np.arange(7 * n_ch, dtype=np.float32).reshape(7, n_ch) / 8
    path = write_bvh(tmp_path / "p.bvh", AXIS_STUDIO, channels, values)
    motion = read_bvh(path, load=False)
    assert motion.rotation_order() == "YXZ"
    streamed = np.concatenate(list(motion.iter_batches(3)))
    assert np.array_equal(streamed, values)
    poses = list(motion.to_poses(batch_size=2))
    k = AXIS_STUDIO.index("RightHandIndex2")
    col = next(j.first_channel for j in motion.joints if j.name == "RightHandIndex2")
    assert poses[6].euler[k].tolist() == [0.0, 0.0, float(values[6, col])]
    assert poses[6].translation[k].tolist() == list(motion.offsets[motion.names.index(
        "RightHandIndex2")].astype(np.float32))


def bad(tmp_path: Path, text: str, name="bad.bvh") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


GOOD_HEAD = "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n}\n"


@pytest.mark.parametrize(
    ("text", "line", "message"),
    [
        ("HIER\n", 1, "file does not start with HIERARCHY"),
        ("HIERARCHY\nROOT Hips\n OFFSET 0 0 0\n", 3, "expected '{' after Hips, got 'OFFSET 0 0 0'"),
        ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 x 0\n", 4,
         "OFFSET has a value that is not a number: 0 x 0"),
        ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0\n", 4, "OFFSET needs 3 numbers, got 2"),
        ("HIERARCHY\nROOT Hips\n{\n CHANNELS 2 Xrotation\n", 4, "CHANNELS says 2 but names 1"),
        ("HIERARCHY\nROOT Hips\n{\n CHANNELS 1 Wrotation\n", 4,
         "unknown or repeated channel 'Wrotation'"),
        ("HIERARCHY\nROOT Hips\n{\n JOINT A\n {\n }\n JOINT A\n", 7, "joint 'A' appears twice"),
        ("HIERARCHY\nROOT Hips\n{\nMOTION\n", 4, "MOTION before every '{' is closed"),
        ("HIERARCHY\nROOT Hips\n{\n}\n", 4, "file ends inside HIERARCHY (no MOTION section)"),
        (GOOD_HEAD + "MOTION\nFrames 2\n", 8, "expected 'Frames: N' after MOTION"),
        (GOOD_HEAD + "MOTION\nFrames: 2\nFrame Time: 0\n", 9,
         "frame time must be positive, got 0.0"),
        (GOOD_HEAD + "MOTION\nFrames: 2\nFrame Time: 0.01\n1 2 3\n", 10,
         "file ends after 1 of 2 frames"),
        (GOOD_HEAD + "MOTION\nFrames: 2\nFrame Time: 0.01\n1 2 3\n1 2\n", 11,
         "frame has 2 values, the HIERARCHY has 3"),
        (GOOD_HEAD + "MOTION\nFrames: 2\nFrame Time: 0.01\n1 2 3\n1 2 abc\n", 11,
         "frame has a value that is not a number"),
        (GOOD_HEAD + "MOTION\nFrames: 1\nFrame Time: 0.01\n1 2 3\n4 5 6\n", 11,
         "more frames than the 1 that Frames: declares"),
    ],
)
def test_errors_name_file_and_line(tmp_path, text, line, message):
    path = bad(tmp_path, text)
    with pytest.raises(BvhFormatError) as info:
        read_bvh(path)
    assert info.value.line == line and info.value.message == message
    assert str(info.value) == f"{path}, line {line}: {message}"


def test_streamed_errors_name_the_line_too(tmp_path):
    path = bad(tmp_path, GOOD_HEAD + "MOTION\nFrames: 3\nFrame Time: 0.01\n1 2 3\n\n4 5 x\n")
    motion = read_bvh(path, load=False)
    with pytest.raises(BvhFormatError, match=r"line 12: frame has a value that is not a number"):
        list(motion.iter_batches(1))


def test_mapping_errors(tmp_path):
    path = bad(tmp_path, GOOD_HEAD + "MOTION\nFrames: 1\nFrame Time: 0.01\n1 2 3\n")
    motion = read_bvh(path)
    with pytest.raises(BvhFormatError, match="cannot tell the skeleton"):
        list(motion.to_poses())
    missing = "58 joints of the legacy skeleton are missing: RightUpLeg, RightLeg, RightFoot, "
    with pytest.raises(BvhFormatError, match=missing + "LeftUpLeg, LeftLeg ..."):
        list(motion.to_poses(skeleton=LEGACY))

    def mixed(name: str) -> list[str]:
        if name == "Spine":
            return ["Zrotation", "Yrotation", "Xrotation"]
        return ["Yrotation", "Xrotation", "Zrotation"]

    path = write_bvh(tmp_path / "mixed.bvh", LEGACY, mixed, np.zeros((1, 177), np.float32))
    with pytest.raises(BvhFormatError) as info:
        list(read_bvh(path).to_poses())
    assert str(info.value) == (f"{path}: joints use different rotation orders (YXZ, ZYX); "
                               "one order for all joints is needed")


def test_unreadable_files(tmp_path):
    with pytest.raises(BvhFormatError, match="cannot open"):
        read_bvh(tmp_path / "missing.bvh")
    broken = tmp_path / "broken.bvh.gz"
    rows = "".join(f"{i} {i * 7 % 13} {i * 0.37:.4f}\n" for i in range(3000))
    text = GOOD_HEAD + "MOTION\nFrames: 3000\nFrame Time: 0.01\n" + rows
    packed = gzip.compress(text.encode())
    broken.write_bytes(packed[: len(packed) // 2])
    with pytest.raises(BvhFormatError, match="cannot read"):
        read_bvh(broken)


def test_reference_root_fills_pose_reference(tmp_path):
    def channels(name: str) -> list[str]:
        return ["Yrotation", "Xrotation", "Zrotation"] + (
            ["Xposition", "Yposition", "Zposition"] if name == "Hips" else []
        )

    values = np.arange(2 * 180, dtype=np.float32).reshape(2, 180)
    path = write_bvh(tmp_path / "plain.bvh", AXIS_STUDIO, channels, values)
    text = path.read_text()
    text = text.replace(
        "ROOT Hips\n",
        "ROOT Reference\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition "
        "Yrotation Xrotation Zrotation\nJOINT Hips\n",
    ).replace("MOTION\n", "}\nMOTION\n")
    head, rows = text.split("Frame Time: 0.01\n")
    rows = "".join(f"1 2 3 4 5 6 {row}\n" for row in rows.splitlines())
    ref_path = tmp_path / "ref.bvh"
    ref_path.write_text(head + "Frame Time: 0.01\n" + rows)
    motion = read_bvh(ref_path)
    assert motion.names[0] == "Reference" and motion.parents[1] == 0
    (first, second) = list(motion.to_poses())
    assert first.reference.tolist() == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    assert first.euler[0].tolist() == [0.0, 1.0, 2.0]  # Hips Y X Z after the reference
    assert first.translation[0].tolist() == [3.0, 4.0, 5.0]
    data = bvh.encode(second, with_disp=False, with_reference=True)
    (back,) = bvh.decode(data)
    assert back.reference.tolist() == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    assert np.array_equal(back.euler, second.euler)

"""Captures out to BVH (``capture.bvh_writer``): the file read by a small BVH parser of its own
(below, Blender's importer conventions, not our reader), by our reader, and replayed as a BVH
broadcast to a Receiver on loopback.

Tolerances, from the text. Angles are written with 6 decimals (text error <= 5e-7 degrees) and
read back as float32 (rounding <= half an ulp: 7.6e-6 degrees at 180), so each angle is within
8.1e-6 degrees = 1.42e-7 rad and a joint's local rotation within 3 x that = 4.3e-7 rad. The
deepest joint of Noitom's tree (a fingertip) is 12 rotations from the root: its global
orientation is within 12 x 4.3e-7 = 5.1e-6 rad, hence ``ANGLE_TOL`` = 6e-6 rad (a quaternion
component within half of it). Positions: each bone's direction is within that angle, over at
most 1.6 m of chain: 8.2e-6 m; the centimetre text (<= 5e-9 m) and float32 reads (<= 3e-7 m at
5 m) add little: ``POS_TOL`` = 1e-5 m.
"""

from __future__ import annotations

import gzip
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import mocapstream
from mocapstream import LOST_UNKNOWN, Receiver, open_capture
from mocapstream.capture.bvh_writer import (
    BvhWriter,
    format_fixed,
    read_lost_sidecar,
    standard_offsets,
    write_bvh,
)
from mocapstream.capture.synthetic import synthetic_frames
from mocapstream.cli import main
from mocapstream.codecs.bvh import POSE_DTYPE
from mocapstream.codecs.bvh_convert import pose_array_to_frames
from mocapstream.quat import ROTATION_ORDERS
from mocapstream.replay import ReplayServer
from mocapstream.skeleton import AXIS_STUDIO, LEGACY

ANGLE_TOL = 6e-6  # rad, see the module's docstring
POS_TOL = 1e-5  # m
FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "walk-60hz.csv.gz"


# --- an independent BVH parser and forward kinematics (Blender's conventions) ---------------


def parse_bvh(path: Path) -> dict:
    """HIERARCHY and MOTION of a BVH file, checked as an importer reads them: joints with parent,
    OFFSET, CHANNELS; End Sites; Frames, Frame Time; every line as many values as channels."""
    raw = path.read_bytes()
    text = (gzip.decompress(raw) if raw[:2] == b"\x1f\x8b" else raw).decode("ascii")
    tokens = iter(text.split("\n"))
    lines = [ln.split() for ln in tokens if ln.strip()]
    assert lines[0] == ["HIERARCHY"]
    joints: list[dict] = []
    stack: list[int | None] = []
    i = 1
    while lines[i][0] != "MOTION":
        word = lines[i]
        if word[0] in ("ROOT", "JOINT"):
            assert (word[0] == "ROOT") == (not joints)
            joints.append({"name": word[1], "parent": stack[-1] if stack else -1,
                           "channels": [], "end": None})
            assert lines[i + 1] == ["{"]
            stack.append(len(joints) - 1)
            i += 2
            continue
        if word == ["End", "Site"]:
            assert lines[i + 1] == ["{"] and lines[i + 2][0] == "OFFSET" and lines[i + 3] == ["}"]
            joints[stack[-1]]["end"] = [float(x) for x in lines[i + 2][1:4]]
            i += 4
            continue
        if word[0] == "OFFSET":
            joints[stack[-1]]["offset"] = np.array([float(x) for x in word[1:4]])
        elif word[0] == "CHANNELS":
            assert int(word[1]) == len(word) - 2
            joints[stack[-1]]["channels"] = word[2:]
        else:
            assert word == ["}"], word
            stack.pop()
        i += 1
    assert not stack
    assert lines[i + 1][0] == "Frames:" and lines[i + 2][:2] == ["Frame", "Time:"]
    n = int(lines[i + 1][1])
    frame_time = float(lines[i + 2][2])
    rows = lines[i + 3 :]
    width = sum(len(j["channels"]) for j in joints)
    assert len(rows) == n and all(len(r) == width for r in rows)
    values = np.array(rows, dtype=np.float64).reshape(n, width)
    return {"joints": joints, "frames": n, "frame_time": frame_time, "values": values}


def _axis_matrix(axis: str, deg: np.ndarray) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    one, zero = np.ones_like(a), np.zeros_like(a)
    rows = {"X": ((one, zero, zero), (zero, c, -s), (zero, s, c)),
            "Y": ((c, zero, s), (zero, one, zero), (-s, zero, c)),
            "Z": ((c, -s, zero), (s, c, zero), (zero, zero, one))}[axis]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def fk(bvh: dict) -> tuple[np.ndarray, np.ndarray]:
    """Global rotation matrices (N, J, 3, 3) and joint positions (N, J, 3) in m: each joint's
    rotation is its rotation channels multiplied in the order listed; a joint with position
    channels is there (in its parent's frame; the root's absolute), else at its OFFSET."""
    values = bvh["values"]
    n = len(values)
    joints = bvh["joints"]
    rot = np.empty((n, len(joints), 3, 3))
    pos = np.empty((n, len(joints), 3))
    col = 0
    for k, j in enumerate(joints):
        local = np.broadcast_to(np.eye(3), (n, 3, 3))
        t = np.broadcast_to(j["offset"], (n, 3)).copy()
        for ch in j["channels"]:
            v = values[:, col]
            col += 1
            if ch.endswith("position"):
                t[:, "XYZ".index(ch[0])] = v
            else:
                local = local @ _axis_matrix(ch[0], v)
        if j["parent"] < 0:
            rot[:, k], pos[:, k] = local, t
        else:
            p = j["parent"]
            rot[:, k] = rot[:, p] @ local
            pos[:, k] = pos[:, p] + np.einsum("nij,nj->ni", rot[:, p], t)
    return rot, pos / 100.0


def quat_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    n = np.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def rotation_error(a: np.ndarray, b: np.ndarray) -> float:
    """Largest angle (rad) between rotation matrices."""
    r = np.einsum("...ji,...jk->...ik", a, b)
    cos = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1) / 2, -1, 1)
    return float(np.arccos(cos).max())


def quat_error(a: np.ndarray, b: np.ndarray) -> float:
    """Largest angle (rad) between unit quaternions (either sign)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    dot = np.clip(np.abs(np.sum(a * b, axis=-1)), 0, 1)
    return float((2 * np.arccos(dot)).max())


def consistent_frames(n: int, skeleton=AXIS_STUDIO, seed: int = 0) -> np.ndarray:
    """Records whose bones keep the standard offsets along Noitom's tree (a BVH without
    displacement places every joint exactly), with random rotations up to 60 degrees."""
    rng = np.random.default_rng(seed)
    poses = np.zeros(n, POSE_DTYPE)
    poses["euler"] = rng.uniform(-60, 60, size=(n, 59, 3))
    trans = np.broadcast_to(standard_offsets(skeleton), (n, 59, 3)).copy()
    trans[:, 0] = rng.uniform(-300, 300, size=(n, 3))
    poses["translation"] = trans
    poses["frame"] = np.arange(n)
    frames = pose_array_to_frames(poses, skeleton=skeleton, rotation_order="YXZ")
    frames["lost"] = 0
    return frames


# --- the file, read by the independent parser --------------------------------------------


@pytest.mark.parametrize("order", ROTATION_ORDERS)
@pytest.mark.parametrize("displacement", [False, True])
def test_the_file_is_a_bvh_whose_kinematics_give_the_records(tmp_path, order, displacement):
    frames = consistent_frames(30)
    out = tmp_path / "take.bvh"
    summary = write_bvh(out, frames, rotation_order=order, displacement=displacement,
                        offsets="first", rate_hz=120)
    bvh = parse_bvh(out)
    joints = bvh["joints"]
    assert [j["name"] for j in joints] == list(AXIS_STUDIO.names)
    assert [j["parent"] for j in joints] == list(AXIS_STUDIO.bvh_parents)
    rot = [f"{a}rotation" for a in order]
    for k, j in enumerate(joints):
        six = k == 0 or displacement
        assert j["channels"] == (["Xposition", "Yposition", "Zposition"] if six else []) + rot
        assert (j["end"] is not None) == (not AXIS_STUDIO.children(k, bvh=True))
    assert bvh["frames"] == 30 and bvh["frame_time"] == 1 / 120
    assert summary["per_avatar"]["0"]["rate_origin"] == "given"
    g, p = fk(bvh)
    assert rotation_error(g, quat_matrix(frames["bone_quat"])) < ANGLE_TOL
    assert np.abs(p - frames["joint_posi"]).max() < POS_TOL
    # OFFSET: the first frame's offsets; the root's is its rest height only
    std = standard_offsets(AXIS_STUDIO)
    offsets = np.array([j["offset"] for j in joints])
    # (measured from float32 positions of up to 3 m: 2.4e-5 cm apart at worst)
    np.testing.assert_allclose(offsets[1:], std[1:], atol=1e-4)
    np.testing.assert_allclose(offsets[0], [0, frames["joint_posi"][0, 0, 1] * 100, 0],
                               atol=1e-4)


def test_legacy_skeleton_has_its_own_tree(tmp_path):
    frames = consistent_frames(5, LEGACY)
    out = tmp_path / "legacy.bvh.gz"
    write_bvh(out, frames, skeleton="legacy", rate_hz=60)
    assert out.read_bytes()[:2] == b"\x1f\x8b"
    bvh = parse_bvh(out)
    assert [j["name"] for j in bvh["joints"]] == list(LEGACY.names)
    assert [j["parent"] for j in bvh["joints"]] == list(LEGACY.bvh_parents)
    _, p = fk(bvh)
    assert np.abs(p - frames["joint_posi"]).max() < POS_TOL
    with open_capture(out) as cap:
        assert cap.metadata["skeleton"] == "legacy"


def test_offsets_first_median_standard(tmp_path):
    frames = synthetic_frames(2.0, 60.0, lost_bursts=0)[0]
    got = {}
    for mode in ("first", "median", "standard"):
        out = tmp_path / f"{mode}.bvh"
        write_bvh(out, frames, offsets=mode, rate_hz=60)
        got[mode] = np.array([j["offset"] for j in parse_bvh(out)["joints"]])
    w = BvhWriter(tmp_path / "probe.bvh", offsets="median")
    w.write(frames)
    from mocapstream import quat
    from mocapstream.codecs.bvh_convert import local_rotations, offsets_in_parents

    parents = AXIS_STUDIO.parent_array(bvh=True)
    g = quat.normalize(frames["bone_quat"].astype(np.float64))
    pos = frames["joint_posi"].astype(np.float64) * 100
    _, gpc = local_rotations(g, parents)
    per_frame = offsets_in_parents(gpc, pos, parents)
    w.abort()
    np.testing.assert_allclose(got["first"][1:], per_frame[0], atol=1e-6)
    np.testing.assert_allclose(got["median"][1:], np.median(per_frame, axis=0), atol=1e-4)
    np.testing.assert_allclose(got["standard"], standard_offsets(), atol=1e-6)  # root: x=z=0
    np.testing.assert_allclose(got["median"][0], [0, np.median(pos[:, 0, 1]), 0], atol=1e-4)
    assert not (tmp_path / "probe.bvh").exists()


def test_the_median_keeps_an_evenly_spaced_bounded_sample(tmp_path, monkeypatch):
    import mocapstream.capture.bvh_writer as bw

    monkeypatch.setattr(bw, "MEDIAN_SAMPLE", 8)
    frames = consistent_frames(37)
    frames["joint_posi"][:, 1:] += np.arange(37)[:, None, None] * 0.001  # offsets drift
    w = BvhWriter(tmp_path / "m.bvh")
    for i in range(0, 37, 5):  # batches that do not line up with the stride
        w.write(frames[i : i + 5])
        assert w._sampled <= 8
    # frames 0, 8, 16, 24, 32: every 8th, counted from the first
    from mocapstream import quat
    from mocapstream.codecs.bvh_convert import local_rotations, offsets_in_parents

    parents = AXIS_STUDIO.parent_array(bvh=True)
    g = quat.normalize(frames["bone_quat"].astype(np.float64))
    _, gpc = local_rotations(g, parents)
    per_frame = offsets_in_parents(gpc, frames["joint_posi"].astype(np.float64) * 100, parents)
    assert w._stride == 8
    offsets, fallback = w.offsets_cm()
    w.abort()
    np.testing.assert_allclose(offsets[1:], np.median(per_frame[::8], axis=0), atol=1e-4)
    assert fallback == []


# --- round trips: our reader, and a BVH broadcast on loopback ----------------------------


@pytest.mark.parametrize("order", ["YXZ", "ZXY"])
def test_a_capture_with_lost_bursts_round_trips_through_our_reader(tmp_path, order):
    frames = synthetic_frames(3.0, 60.0, lost_bursts=3)[0]
    assert (frames["lost"] == 1).any()
    out = tmp_path / "walk.bvh"
    summary = write_bvh(out, frames, rotation_order=order, displacement=True,
                        lost_sidecar=True)
    side = tmp_path / "walk.lost.csv"
    assert summary["per_avatar"]["0"]["lost_sidecar"] == str(side)
    assert summary["per_avatar"]["0"]["rate_hz"] == 60.0  # from the receive times
    with open_capture(out) as cap:
        assert cap.rotation_order == order and cap.rate_hz == 60.0
        back = np.concatenate(list(cap.frames()))
    assert quat_error(back["bone_quat"], frames["bone_quat"]) < ANGLE_TOL
    assert np.abs(back["joint_posi"] - frames["joint_posi"]).max() < POS_TOL
    assert (back["lost"] == LOST_UNKNOWN).all()  # BVH has no place for Lost
    numbers, lost, names = read_lost_sidecar(side)
    assert names == list(AXIS_STUDIO.names)
    np.testing.assert_array_equal(numbers, frames["frame"])
    np.testing.assert_array_equal(lost, frames["lost"])


def test_without_displacement_our_reader_places_joints_by_the_offsets(tmp_path):
    frames = consistent_frames(40)
    out = tmp_path / "c.bvh"
    write_bvh(out, frames, rate_hz=60)
    with open_capture(out) as cap:
        back = np.concatenate(list(cap.frames()))
    assert quat_error(back["bone_quat"], frames["bone_quat"]) < ANGLE_TOL
    assert np.abs(back["joint_posi"] - frames["joint_posi"]).max() < POS_TOL


@pytest.mark.parametrize("displacement", [False, True])
async def test_the_file_replayed_as_a_bvh_broadcast_gives_the_records(tmp_path, displacement):
    frames = consistent_frames(90, seed=3)
    out = tmp_path / "r.bvh"
    write_bvh(out, frames, rotation_order="ZXY", displacement=displacement, rate_hz=240)
    async with Receiver(udp=("127.0.0.1", 0), format="bvh", rotation_order="ZXY",
                        capacity=1024) as rx:
        async with ReplayServer(out, udp=rx.bound_address, format="bvh", speed=8) as srv:
            s = await srv.wait_done(30)
        await rx.wait_for_frames(90, timeout=10)
        got = rx.latest(90, avatar=0)
    assert s["frames_sent"] == 90 and s["rate_hz"] == pytest.approx(240.0)
    if not displacement:  # only Hips's translation travels: the others are the file's OFFSETs
        assert np.isnan(got["translation"][:, 1:]).all()
        offsets = np.array([j["offset"] for j in parse_bvh(out)["joints"]])
        got = got.copy()
        got["translation"][:, 1:] = offsets[1:]
    back = pose_array_to_frames(got, rotation_order="ZXY")
    np.testing.assert_array_equal(back["frame"], np.arange(90))
    assert quat_error(back["bone_quat"], frames["bone_quat"]) < ANGLE_TOL
    assert np.abs(back["joint_posi"] - frames["joint_posi"]).max() < POS_TOL


# --- NaN and Lost -------------------------------------------------------------------------


def test_nan_rotations_and_positions_hold_their_last_value(tmp_path):
    frames = consistent_frames(12)
    fa, hand, hips = (AXIS_STUDIO.index(n) for n in ("RightForeArm", "RightHand", "Hips"))
    thumb = AXIS_STUDIO.index("LeftHandThumb1")
    frames["bone_quat"][5, fa] = np.nan  # the forearm and (relative to it) the hand
    frames["bone_quat"][0:2, thumb] = np.nan  # before any value: the rest pose
    frames["joint_posi"][7, hips] = np.nan
    frames["lost"][3] = LOST_UNKNOWN
    frames["lost"][4, 2] = 1
    out = tmp_path / "n.bvh"
    summary = write_bvh(out, frames, lost_sidecar=True, rate_hz=60)["per_avatar"]["0"]
    assert summary["held_rotations"] == 1 + 1 + 2 + 2  # forearm, hand; thumb1, thumb2 twice
    assert summary["held_positions"] == 1
    bvh = parse_bvh(out)
    cols = {}
    c = 0
    for k, j in enumerate(bvh["joints"]):
        cols[k] = slice(c, c + len(j["channels"]))
        c += len(j["channels"])
    v = bvh["values"]
    np.testing.assert_array_equal(v[5, cols[fa]], v[4, cols[fa]])
    np.testing.assert_array_equal(v[5, cols[hand]], v[4, cols[hand]])
    assert not np.array_equal(v[6, cols[fa]], v[5, cols[fa]])  # moves on after
    np.testing.assert_array_equal(v[0:2, cols[thumb]], 0.0)
    np.testing.assert_array_equal(v[7, cols[hips]][:3], v[6, cols[hips]][:3])
    assert np.isfinite(v).all()
    _, lost, _ = read_lost_sidecar(tmp_path / "n.lost.csv")
    np.testing.assert_array_equal(lost, frames["lost"])
    assert ",,," in (tmp_path / "n.lost.csv").read_text().splitlines()[4]  # unknown: empty


def test_a_capture_without_positions_gets_standard_offsets(tmp_path):
    frames = consistent_frames(6)
    frames["joint_posi"][:, 1:] = np.nan  # a recording of a BVH stream without displacement
    summary = write_bvh(tmp_path / "s.bvh", frames, rate_hz=60)["per_avatar"]["0"]
    assert summary["offsets_from_standard"] == list(AXIS_STUDIO.names[1:])
    offsets = np.array([j["offset"] for j in parse_bvh(tmp_path / "s.bvh")["joints"]])
    np.testing.assert_allclose(offsets[1:], standard_offsets()[1:], atol=1e-6)


# --- files: avatars, atomic writes ---------------------------------------------------------


def test_one_file_per_avatar_as_the_csv_writer_does(tmp_path):
    a, b = synthetic_frames(1.0, 60.0, performers=2)
    mixed = np.concatenate([b[:30], a, b[30:]])  # avatar 1 first seen
    out = tmp_path / "two.bvh"
    summary = write_bvh(out, mixed, lost_sidecar=True)
    assert summary["files"] == {"1": str(out), "0": str(tmp_path / "two.avatar0.bvh")}
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "two.avatar0.bvh", "two.avatar0.lost.csv", "two.bvh", "two.lost.csv"]
    with open_capture(tmp_path / "two.avatar0.bvh") as cap:
        back = np.concatenate(list(cap.frames()))
    assert quat_error(back["bone_quat"], a["bone_quat"]) < ANGLE_TOL


def test_nothing_appears_unless_complete(tmp_path):
    frames = consistent_frames(20)

    def failing():
        yield frames[:10]
        raise RuntimeError("source died")

    with pytest.raises(RuntimeError, match="source died"):
        write_bvh(tmp_path / "f.bvh", failing(), lost_sidecar=True)
    assert list(tmp_path.iterdir()) == []  # no file, no spool, no partial
    (tmp_path / "keep.bvh").write_text("old")
    with pytest.raises(FileExistsError):
        write_bvh(tmp_path / "keep.bvh", frames)
    assert (tmp_path / "keep.bvh").read_text() == "old"
    write_bvh(tmp_path / "keep.bvh", frames, overwrite=True, rate_hz=60)
    assert parse_bvh(tmp_path / "keep.bvh")["frames"] == 20
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.bvh"]


def test_write_bvh_is_a_lazy_public_name():
    assert mocapstream.write_bvh is write_bvh


# --- the text ---------------------------------------------------------------------------------


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=1, max_size=40),
       st.integers(0, 9))
def test_fixed_text_is_the_value_to_its_last_decimal(values, decimals):
    """Python's "%.{d}f" shape; the value to half a unit of the last decimal (and float64's
    own rounding of v * 10^d); "-" only on a value that does not round to zero."""
    text = format_fixed(np.array(values).reshape(1, -1), decimals).decode()
    assert text.endswith("\n") and "  " not in text
    tokens = text[:-1].split(" ")
    assert len(tokens) == len(values)
    for t, x in zip(tokens, values, strict=True):
        head, _, tail = t.lstrip("-").partition(".")
        assert head.isdigit() and (head == "0" or not head.startswith("0"))
        assert len(tail) == decimals and (tail.isdigit() or decimals == 0)
        assert abs(float(t) - x) <= 0.5 * 10.0**-decimals + abs(x) * 4e-16
        assert t.startswith("-") == (float(t) != 0 and x < 0)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(ROTATION_ORDERS), st.booleans())
def test_random_orientations_round_trip_in_every_order(tmp_path_factory, seed, order, lock):
    """Random global orientations (some exactly at gimbal lock: the middle angle +-90) through
    the writer's text and our reader, within the tolerance."""
    rng = np.random.default_rng(seed)
    n = 4
    q = rng.normal(size=(n, 59, 4))
    frames = consistent_frames(n, seed=seed % 1000)
    if lock:
        poses = np.zeros(n, POSE_DTYPE)
        euler = rng.uniform(-180, 180, size=(n, 59, 3))
        euler[:, ::3, 1] = rng.choice([-90.0, 90.0], size=(n, 20))
        poses["euler"] = euler
        poses["translation"] = standard_offsets()
        frames = pose_array_to_frames(poses, rotation_order=order)
    else:
        frames["bone_quat"] = q / np.linalg.norm(q, axis=-1, keepdims=True)
    out = tmp_path_factory.mktemp("h") / "r.bvh"
    write_bvh(out, frames, rotation_order=order, displacement=True, rate_hz=60)
    with open_capture(out) as cap:
        back = np.concatenate(list(cap.frames()))
    assert quat_error(back["bone_quat"], frames["bone_quat"]) < ANGLE_TOL
    assert np.abs(back["joint_posi"] - frames["joint_posi"]).max() < POS_TOL


# --- the command line ---------------------------------------------------------------------


def test_convert_from_csv_csv_gz_mcap_and_bvh(tmp_path, capsys):
    src_gz = FIXTURE
    plain = tmp_path / "walk.csv"
    plain.write_bytes(gzip.decompress(src_gz.read_bytes()))
    mcap = tmp_path / "walk.mcap"
    assert main(["convert", str(src_gz), str(mcap)]) == 0
    want = np.concatenate(list(open_capture(src_gz).frames()))
    for src in (src_gz, plain, mcap):
        out = tmp_path / f"{src.name}.bvh"
        assert main(["convert", str(src), str(out), "--rotation-order", "zxy",
                     "--lost-sidecar"]) == 0
        bvh = parse_bvh(out)
        assert bvh["joints"][1]["channels"] == ["Zrotation", "Xrotation", "Yrotation"]
        assert bvh["frame_time"] == 1 / 60  # the rate in the name / the receive times
        g, _ = fk(bvh)
        assert rotation_error(g, quat_matrix(want["bone_quat"])) < ANGLE_TOL
        _, lost, _ = read_lost_sidecar(tmp_path / f"{src.name}.lost.csv")
        np.testing.assert_array_equal(lost, want["lost"])
    again = tmp_path / "again.bvh.gz"
    assert main(["convert", str(tmp_path / "walk.mcap.bvh"), str(again), "--displacement",
                 "--json"]) == 0
    bvh = parse_bvh(again)
    assert all(len(j["channels"]) == 6 for j in bvh["joints"])
    assert bvh["joints"][1]["channels"][3:] == ["Yrotation", "Xrotation", "Zrotation"]
    g, _ = fk(bvh)
    assert rotation_error(g, quat_matrix(want["bone_quat"])) < 2 * ANGLE_TOL  # twice the text


def test_convert_says_what_bvh_cannot_take(tmp_path, capsys):
    frames = consistent_frames(10)
    frames["joint_posi"][:, 1:] = np.nan
    frames["bone_quat"][3, 4] = np.nan
    csv = tmp_path / "take.csv"
    mocapstream.write_csv(csv, frames)
    capsys.readouterr()
    assert main(["convert", str(csv), str(tmp_path / "t.bvh")]) == 0
    err = capsys.readouterr().err
    assert "the input states no rate: Frame Time is 1/60 s (give --rate)" in err
    assert "58 joints have no position in the capture" in err
    assert "NaN joint rotations" in err
    assert math.isclose(parse_bvh(tmp_path / "t.bvh")["frame_time"], 1 / 60)


@pytest.mark.parametrize("args", [
    ["--offsets", "first"], ["--displacement"], ["--lost-sidecar"],
])
def test_bvh_options_for_another_output_are_usage_errors(tmp_path, capsys, args):
    assert main(["convert", str(FIXTURE), str(tmp_path / "x.mcap"), *args]) == 2
    assert "applies to .bvh output only" in capsys.readouterr().err
    assert not (tmp_path / "x.mcap").exists()


def test_a_skeleton_the_input_contradicts_is_refused(tmp_path, capsys):
    assert main(["convert", str(FIXTURE), str(tmp_path / "x.bvh"), "--skeleton", "legacy"]) == 2
    assert "states the axis-studio skeleton, not legacy" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_create_capture_gives_the_bvh_sink_and_a_recording_refuses_it(tmp_path):
    from mocapstream import CaptureError, create_capture
    from mocapstream.capture.recorder import open_sink

    frames = consistent_frames(8)
    out = tmp_path / "s.bvh"
    with create_capture(out, rotation_order="ZXY", rate_hz=30, offsets="standard") as sink:
        sink.write(frames[:4])
        sink.write(frames[4:])
        assert not out.exists()  # a BVH file appears only when complete
    bvh = parse_bvh(out)
    assert bvh["frames"] == 8 and bvh["frame_time"] == 1 / 30
    assert bvh["joints"][3]["channels"] == ["Zrotation", "Xrotation", "Yrotation"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.bvh"]
    with pytest.raises(CaptureError, match="not BVH"):
        open_sink(tmp_path / "r.bvh")
    assert not (tmp_path / "r.bvh").exists()


# --- values the text cannot carry, errors, the rate ------------------------------------------


def _columns(bvh: dict) -> dict[int, slice]:
    """Joint index -> its columns in a MOTION line."""
    cols, c = {}, 0
    for k, j in enumerate(bvh["joints"]):
        cols[k] = slice(c, c + len(j["channels"]))
        c += len(j["channels"])
    return cols


def _json_summary(out: str) -> dict:
    import json

    return json.loads(out.strip().splitlines()[-1])


def test_an_out_of_range_position_is_held_and_counted_not_fatal(tmp_path, capsys):
    """One garbage value (2e7 m, or inf) in an hour-long take must not stop its export: it is
    held like NaN, with its own count, and so are the offsets computed from it."""
    from mocapstream import create_capture

    frames = synthetic_frames(10.0, 60.0)[0]  # 600 frames: the bad ones past the first block
    assert np.isfinite(frames["joint_posi"]).all()
    frames["joint_posi"][300, 5] = 2e7
    frames["joint_posi"][400, 0, 1] = np.inf  # the Hips
    src = tmp_path / "bad.mcap"
    with create_capture(src) as sink:
        sink.write(frames)
    out = tmp_path / "bad.bvh"
    assert main(["convert", str(src), str(out), "--displacement", "--json"]) == 0
    captured = capsys.readouterr()
    s = _json_summary(captured.out)["bvh_output"]["0"]
    # joint 5's own translation and its children's offsets (computed from it); the Hips' own
    # position and its children's offsets
    kids5, kids0 = (len(AXIS_STUDIO.children(k, bvh=True)) for k in (5, 0))
    assert s["held_out_of_range"] == 1 + kids5 + 1 + kids0
    assert s["held_positions"] == 0 and s["held_rotations"] == 0
    assert f"{1 + kids5 + 1 + kids0} positions or offsets beyond 1e+09 cm" in captured.err
    bvh = parse_bvh(out)
    v, cols = bvh["values"], _columns(bvh)
    assert bvh["frames"] == 600 and np.isfinite(v).all() and np.abs(v).max() < 1e4
    np.testing.assert_array_equal(v[300, cols[5]][:3], v[299, cols[5]][:3])
    np.testing.assert_array_equal(v[400, cols[0]][:3], v[399, cols[0]][:3])
    assert not np.array_equal(v[301, cols[5]][:3], v[300, cols[5]][:3])  # moves on after
    # without displacement the Hips position is held the same way
    assert main(["convert", str(src), str(tmp_path / "b3.bvh"), "--json"]) == 0
    s = _json_summary(capsys.readouterr().out)["bvh_output"]["0"]
    assert s["held_out_of_range"] == 1 and s["held_positions"] == 0


@pytest.mark.parametrize("mode", ["first", "median"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, 2e7])
def test_a_bad_position_is_never_an_offset(tmp_path, mode, bad):
    """NaN, inf or an out-of-range position in the first frames (for ``median``: in most of
    them) leaves the joint's OFFSET to the frames that place it."""
    frames = consistent_frames(5)
    j = AXIS_STUDIO.index("RightForeArm")
    frames["joint_posi"][: 1 if mode == "first" else 3, j] = bad
    s = write_bvh(tmp_path / "o.bvh", frames, offsets=mode, rate_hz=60)["per_avatar"]["0"]
    assert s["offsets_from_standard"] == []  # the good frames gave every joint's offset
    offsets = np.array([jt["offset"] for jt in parse_bvh(tmp_path / "o.bvh")["joints"]])
    np.testing.assert_allclose(offsets[1:], standard_offsets()[1:], atol=1e-4)


def test_first_offsets_of_a_joint_missing_from_the_first_frame(tmp_path):
    frames = consistent_frames(4)
    j = AXIS_STUDIO.index("LeftLeg")
    frames["joint_posi"][0, j] = np.nan  # the whole first frame for that joint
    frames["joint_posi"][1, j] += 0.01  # its second frame: 1 cm further along x
    write_bvh(tmp_path / "f.bvh", frames, offsets="first", rate_hz=60)
    offsets = np.array([jt["offset"] for jt in parse_bvh(tmp_path / "f.bvh")["joints"]])
    assert np.isfinite(offsets).all()
    assert np.abs(offsets[j] - standard_offsets()[j]).max() > 0.5  # frame 1's, not standard


def test_format_fixed_refuses_what_it_cannot_write_with_a_typed_error():
    from mocapstream.capture.bvh_writer import BvhValueError
    from mocapstream.errors import MocapstreamError

    for bad in (np.nan, np.inf, 2e9):
        with pytest.raises(BvhValueError, match=r"row 1, channel 2") as info:
            format_fixed(np.array([[0.0, 0.0, 0.0], [1.0, 2.0, bad]]))
        assert isinstance(info.value, MocapstreamError)


def test_a_data_error_is_status_1_not_a_usage_error(tmp_path, capsys, monkeypatch):
    """Usage (2) is the arguments' fault; a plain ValueError from the data path is 1."""

    def broken(self, frames):
        raise ValueError("the data is bad")

    monkeypatch.setattr(BvhWriter, "write", broken)
    assert main(["convert", str(FIXTURE), str(tmp_path / "x.bvh")]) == 1
    assert "the data is bad" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_an_existing_sidecar_is_refused_before_a_spool_is_made(tmp_path):
    side = tmp_path / "b.lost.csv"
    side.write_text("keep\n")
    with pytest.raises(FileExistsError):
        BvhWriter(tmp_path / "b.bvh", lost_sidecar=side)
    assert [p.name for p in tmp_path.iterdir()] == ["b.lost.csv"]  # no spool left behind
    assert side.read_text() == "keep\n"


def _convert_to_parquet(src, dst):
    pytest.importorskip("pyarrow")
    assert main(["convert", str(src), str(dst)]) == 0


@pytest.mark.parametrize("kind", ["mcap", "csv-name", "csv.gz-name", "bvh", "mcap-recorded",
                                  "parquet"])
def test_frame_time_is_the_rate_the_input_states(tmp_path, capsys, kind):
    """A 120 Hz capture of every kind that can state its rate: MCAP by its receive times (or,
    without them, its recorded rate), CSV by its name, BVH by its Frame Time, Parquet by its
    receive times. The input's rate wins over --rate."""
    from mocapstream.capture.synthetic import write_synthetic

    if kind in ("mcap", "bvh", "parquet"):
        src = tmp_path / f"s.{kind if kind != 'parquet' else 'mcap'}"
        write_synthetic(src, 1.0, 120.0)
    else:
        src = tmp_path / f"s-120hz.{'csv.gz' if kind == 'csv.gz-name' else 'csv'}"
        write_synthetic(src, 1.0, 120.0)
    if kind == "mcap-recorded":  # no receive times: the rate its CSV's name stated
        assert main(["convert", str(src), str(tmp_path / "r.mcap")]) == 0
        src = tmp_path / "r.mcap"
    if kind == "parquet":
        _convert_to_parquet(src, tmp_path / "p.parquet")
        src = tmp_path / "p.parquet"
    capsys.readouterr()
    out = tmp_path / "out.bvh"
    assert main(["convert", str(src), str(out), "--rate", "30"]) == 0
    assert "states no rate" not in capsys.readouterr().err
    assert parse_bvh(out)["frame_time"] == 1 / 120


def test_a_csv_that_states_no_rate_says_where_a_rate_goes(tmp_path, capsys):
    """A dataset CSV carries no receive times: only its name can state its rate."""
    from mocapstream.capture.synthetic import write_synthetic

    src = tmp_path / "s120.csv"
    write_synthetic(src, 1.0, 120.0)
    assert main(["convert", str(src), str(tmp_path / "a.bvh")]) == 0
    err = capsys.readouterr().err
    assert ("the input states no rate: Frame Time is 1/60 s (give --rate); a CSV states its "
            "rate only in its name, e.g. take-120hz.csv\n") in err
    assert parse_bvh(tmp_path / "a.bvh")["frame_time"] == 1 / 60
    assert main(["convert", str(src), str(tmp_path / "b.bvh"), "--rate", "120"]) == 0
    assert "states no rate" not in capsys.readouterr().err
    assert parse_bvh(tmp_path / "b.bvh")["frame_time"] == 1 / 120

"""Real Axis Neuron streams end to end: BVH motion files in ``info`` and ``convert``, skeleton and
rotation order as the file or format states them (a contradiction refused), the bone-offset
warning, NaN positions said once, and the README's replay fault example."""

from __future__ import annotations

import io
import json
import re
import shlex
import socket
from pathlib import Path

import numpy as np
import pytest

from mocapstream import Receiver, read_csv, write_csv
from mocapstream.capture.bvh_file import BvhSettingsError, read_bvh
from mocapstream.capture.mcap import McapWriter, read_mcap
from mocapstream.capture.pose_records import FrameRecords
from mocapstream.cli import build_parser, main
from mocapstream.cli.record import resolve_skeleton
from mocapstream.cli.replay import format_summary
from mocapstream.codecs import bvh
from mocapstream.codecs.bvh_convert import (
    frames_to_poses,
    offset_mismatch,
    pose_array_to_frames,
    poses_to_frames,
)
from mocapstream.live.view import LiveView
from mocapstream.replay import ReplayServer
from mocapstream.skeleton import AXIS_STUDIO, LEGACY, Skeleton, for_format
from mocapstream.synth import bone_offsets, generate

REPO = Path(__file__).resolve().parents[1]
TAKE = "axis-neuron-legacy-take.bvh.gz"
ZXY6 = ["Zrotation", "Xrotation", "Yrotation", "Xposition", "Yposition", "Zposition"]


def write_bvh(path: Path, skel: Skeleton, values: np.ndarray, *, six: bool, order: str = "ZXY",
              frame_time: float = 0.01) -> Path:
    """A BVH file as Perception Neuron exports it: ``skel``'s joints in Noitom's tree with the
    skeleton's standard offsets (cm), ``order`` rotation channels, and with ``six`` position
    channels on every joint (else on the root only). ``values`` in the file's column order."""
    offsets = bone_offsets(skel, bvh=True) * 100.0
    rot = [f"{a}rotation" for a in order]
    lines = ["HIERARCHY"]

    def emit(i: int, depth: int) -> None:
        pad = "  " * depth
        lines.extend([f"{pad}{'ROOT' if i == 0 else 'JOINT'} {skel.names[i]}", pad + "{",
                      f"{pad}  OFFSET {' '.join(f'{v:.4f}' for v in offsets[i])}"])
        ch = [*rot, "Xposition", "Yposition", "Zposition"] if six or i == 0 else rot
        lines.append(f"{pad}  CHANNELS {len(ch)} {' '.join(ch)}")
        for k in skel.children(i, bvh=True):
            emit(k, depth + 1)
        lines.append(pad + "}")

    emit(0, 0)
    lines += ["MOTION", f"Frames: {len(values)}", f"Frame Time: {frame_time}"]
    lines += [" ".join(f"{v:.6f}" for v in row) for row in values]
    path.write_text("\r\n".join(lines) + "\r\n")
    return path


def zxy_take(tmp_path: Path, n: int = 4) -> tuple[Path, np.ndarray, np.ndarray]:
    """A ZXY, six-channel Axis Studio file with known rotations: (path, euler, translation)
    with euler in Z, X, Y (file order) degrees and translation in cm, per frame and joint."""
    rng = np.random.default_rng(5)
    euler = rng.uniform(-60, 60, (n, 59, 3)).round(2)
    trans = np.broadcast_to(bone_offsets(AXIS_STUDIO, bvh=True) * 100.0, (n, 59, 3)).copy()
    trans[:, 0] = [[10.0 * f, 95.0, -3.0 * f] for f in range(n)]
    values = np.concatenate((euler, trans), axis=2).reshape(n, -1)
    return write_bvh(tmp_path / "zxy.bvh", AXIS_STUDIO, values, six=True), euler, trans


def matrix_fk(euler_zxy: np.ndarray, trans_cm: np.ndarray, skel: Skeleton) -> np.ndarray:
    """Joint positions (m) with rotation matrices, R = Rz Rx Ry per joint (BVH's convention for
    a Zrotation Xrotation Yrotation channel line): independent of the code under test."""

    def rot(axis: str, deg: float) -> np.ndarray:
        c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
        return {"X": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
                "Y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
                "Z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]

    parents = skel.parent_array(bvh=True)
    out = np.empty(trans_cm.shape)
    for f in range(len(euler_zxy)):
        g = [None] * 59
        for k in range(59):
            local = rot("Z", euler_zxy[f, k, 0]) @ rot("X", euler_zxy[f, k, 1]) @ rot(
                "Y", euler_zxy[f, k, 2])
            if k == 0:
                g[0], out[f, 0] = local, trans_cm[f, 0] / 100.0
            else:
                p = parents[k]
                g[k] = g[p] @ local
                out[f, k] = out[f, p] + g[p] @ trans_cm[f, k] / 100.0
    return out


# --- BVH motion files as input -------------------------------------------------------------


def test_info_reads_a_bvh_file_by_name_or_content(tmp_path, capsys):
    path, _, _ = zxy_take(tmp_path)
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().err  # human text on stderr
    for want in ("BVH motion file", "frames      4", "rate        100 Hz",
                 "skeleton    axis-studio", "rotation    ZXY", "translation every joint"):
        assert want in out, out
    renamed = tmp_path / "take.dat"
    renamed.write_bytes(path.read_bytes())
    assert main(["info", str(renamed), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 4 and info["rate_hz"] == 100.0 and info["joints"] == 59
    assert (info["skeleton"], info["rotation_order"]) == ("axis-studio", "ZXY")
    assert info["per_joint_translation"] is True and info["channels"] == 59 * 6


def test_info_on_the_real_take(realdata_dir, capsys):
    assert main(["info", str(realdata_dir / TAKE), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert (info["frames"], info["rate_hz"], info["skeleton"], info["rotation_order"]) == (
        2156, 125.0, "legacy", "YXZ")
    assert info["per_joint_translation"] is False and info["root_translation"] is True
    assert main(["info", str(realdata_dir / TAKE)]) == 0
    assert "translation root only" in capsys.readouterr().err


def test_convert_bvh_to_csv_and_mcap_gives_the_known_positions(tmp_path, capsys):
    path, euler, trans = zxy_take(tmp_path)
    want = matrix_fk(euler, trans, AXIS_STUDIO)
    assert main(["convert", str(path), str(tmp_path / "t.csv")]) == 0
    assert main(["convert", str(path), str(tmp_path / "t.mcap"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (summary["frames"], summary["skeleton"], summary["rotation_order"]) == (
        4, "axis-studio", "ZXY")
    csv = np.concatenate(list(read_csv(tmp_path / "t.csv")))
    mcap = np.concatenate(list(read_mcap(tmp_path / "t.mcap", strict=True)))
    for got in (csv, mcap):
        assert got["frame"].tolist() == [0, 1, 2, 3]
        np.testing.assert_allclose(got["joint_posi"], want, atol=2e-6)
        assert np.isnan(got["sensor_quat"]).all()  # a BVH file carries no sensor data
    np.testing.assert_array_equal(csv["joint_posi"], mcap["joint_posi"])
    np.testing.assert_array_equal(csv["bone_quat"], mcap["bone_quat"])
    # the same forward kinematics as a live BVH stream: encode, decode, records
    motion = read_bvh(path)
    wire = b"".join(bvh.encode(p, with_disp=True) for p in motion.to_poses())
    live = np.zeros(4, bvh.POSE_DTYPE)
    assert bvh.decode_into(wire, live, rotation_order="ZXY") == 4
    live_frames = pose_array_to_frames(live, skeleton=AXIS_STUDIO, rotation_order="ZXY")
    np.testing.assert_array_equal(live_frames["joint_posi"], mcap["joint_posi"])
    np.testing.assert_array_equal(live_frames["bone_quat"], mcap["bone_quat"])


def test_convert_the_real_take_as_the_live_bvh_path(realdata_dir, tmp_path, capsys):
    take = realdata_dir / TAKE
    assert main(["convert", str(take), str(tmp_path / "take.mcap")]) == 0
    got = np.concatenate(list(read_mcap(tmp_path / "take.mcap", strict=True)))
    assert len(got) == 2156 and np.isfinite(got["joint_posi"]).all()
    motion = read_bvh(take)
    poses = list(motion.to_poses())
    wire = b"".join(bvh.encode(p, header="bvh-legacy", with_disp=True) for p in poses)
    live = np.zeros(2156, bvh.POSE_DTYPE)
    assert bvh.decode_into(wire, live, rotation_order="YXZ") == 2156
    want = pose_array_to_frames(live, skeleton=LEGACY, rotation_order="YXZ")
    np.testing.assert_array_equal(got["joint_posi"], want["joint_posi"])
    np.testing.assert_array_equal(got["bone_quat"], want["bone_quat"])
    # the Hips translation is the file's own, in metres
    np.testing.assert_allclose(got["joint_posi"][:, 0] * 100.0, motion.values[:, :3], atol=2e-4)


def test_unsupported_input_names_the_input(tmp_path, capsys):
    odd = tmp_path / "take.txt"
    odd.write_text("hello")
    assert main(["convert", str(odd), str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err
    assert f"{odd}: unknown input format" in err and "x.csv" not in err
    broken = tmp_path / "broken.bvh"
    broken.write_text("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0\n")
    assert main(["convert", str(broken), str(tmp_path / "y.mcap")]) == 1  # bad data: 1
    assert f"{broken}, line 4: OFFSET needs 3 numbers, got 2" in capsys.readouterr().err
    assert not (tmp_path / "y.mcap").exists()
    assert main(["info", str(broken)]) == 1
    assert f"{broken}, line 4" in capsys.readouterr().err


# --- skeleton and rotation order -----------------------------------------------------------


def test_a_zxy_file_read_as_yxz_is_a_metre_off_so_a_contradiction_is_refused(tmp_path, capsys):
    path, _, _ = zxy_take(tmp_path)
    right = poses_to_frames(read_bvh(path).to_poses())["joint_posi"]
    wrong = poses_to_frames(
        [p.__class__(**{**p.__dict__, "rotation_order": "YXZ"}) for p in read_bvh(path).to_poses()]
    )["joint_posi"]
    assert np.linalg.norm(right - wrong, axis=-1).max() > 0.5  # why the file's order must win
    assert main(["convert", str(path), str(tmp_path / "x.csv"), "--rotation-order", "YXZ"]) == 2
    err = capsys.readouterr().err
    assert f"{path}: its CHANNELS lines give rotation order ZXY, not YXZ as asked" in err
    assert main(["convert", str(path), str(tmp_path / "x.csv"), "--skeleton", "legacy"]) == 2
    assert f"{path}: its joint names are the axis-studio (Neck1) skeleton, not legacy" in (
        capsys.readouterr().err)
    assert not (tmp_path / "x.csv").exists()
    # agreeing options are fine
    assert main(["convert", str(path), str(tmp_path / "x.csv"), "--rotation-order", "zxy",
                 "--skeleton", "axis-studio"]) == 0
    to = ("127.0.0.1", 9)
    with pytest.raises(BvhSettingsError, match="not YXZ as asked"):
        ReplayServer([path], udp=to, format="bvh", rotation_order="YXZ")._open_sources()
    with pytest.raises(BvhSettingsError, match="not legacy as asked"):
        ReplayServer([path], udp=to, format="bvh", skeleton="legacy")._open_sources()


def test_the_skeleton_default_follows_the_format():
    for fmt in ("bvh-legacy", "bvh-string", "calc-legacy"):
        assert for_format(fmt) is LEGACY
        assert Receiver(udp=("127.0.0.1", 0), format=fmt).skeleton is LEGACY
    for fmt in ("calc", "bvh"):
        assert for_format(fmt) is AXIS_STUDIO
        assert Receiver(udp=("127.0.0.1", 0), format=fmt).skeleton is AXIS_STUDIO
    assert for_format("bvh-legacy", "axis-studio") is AXIS_STUDIO  # an explicit choice wins
    parser = build_parser()
    for command in ("listen", "record", "publish"):
        extra = ["--out", "x.mcap"] if command == "record" else []
        args = parser.parse_args([command, "--format", "bvh-string", *extra])
        assert args.skeleton is None
        resolve_skeleton(args)
        assert args.skeleton == "legacy"
        args = parser.parse_args([command, "--format", "bvh", *extra])
        resolve_skeleton(args)
        assert args.skeleton == "axis-studio"
    help_text = parser._subparsers._group_actions[0].choices["listen"].format_help()
    assert "legacy for Axis Neuron's bvh-legacy, bvh-string and calc-legacy" in " ".join(
        help_text.split())


async def test_replay_says_which_rotation_order_and_skeleton_go_out(tmp_path):
    path, euler, _ = zxy_take(tmp_path)
    async with Receiver(udp=("127.0.0.1", 0), format="bvh", rotation_order="ZXY") as rx:
        async with ReplayServer([path], udp=rx.bound_address, format="bvh", fps=500) as srv:
            s = await srv.wait_done(10)
        await rx.wait_for_frames(4, timeout=10)
        got = rx.latest(4, avatar=0)
    np.testing.assert_allclose(got["euler"], euler, atol=1e-4)
    assert s["sent_as"] == [{"capture": str(path), "skeleton": "axis-studio",
                             "skeleton_origin": "the BVH file", "rotation_order": "ZXY",
                             "rotation_order_origin": "the BVH file"}]
    assert (f"sent as: {path}: rotation order ZXY (the BVH file), skeleton axis-studio "
            "(the BVH file)") in format_summary(s)
    # records go out in the asked order (replay --rotation-order) and the format's skeleton
    frames = generate(20, 60.0, seed=2)
    async with Receiver(udp=("127.0.0.1", 0), format="bvh-legacy", rotation_order="ZXY") as rx:
        async with ReplayServer(frames, udp=rx.bound_address, format="bvh-legacy", fps=500,
                                rotation_order="ZXY") as srv:
            s = await srv.wait_done(10)
        await rx.wait_for_frames(20, timeout=10)
        got = rx.latest(20, avatar=0)
    want = frames_to_poses(frames, skeleton=LEGACY, rotation_order="ZXY")
    np.testing.assert_array_equal(got["euler"], np.stack([p.euler for p in want]))
    assert "rotation order ZXY (option), skeleton legacy (format default)" in format_summary(s)


def _send_poses(address, poses, header="bvh", with_disp=True) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for p in poses:
            s.sendto(bvh.encode(p, header=header, with_disp=with_disp), address)


def legacy_poses(n: int = 6):
    """Poses of a legacy-skeleton stream with its standard bone offsets (Axis Neuron's)."""
    frames = generate(n, 60.0, seed=1, skeleton=LEGACY)
    return frames_to_poses(frames, skeleton=LEGACY)


def test_offset_mismatch_on_the_real_take(realdata_dir):
    pose = next(read_bvh(realdata_dir / TAKE, load=False).to_poses())
    assert offset_mismatch(pose.translation, LEGACY) is None
    message = offset_mismatch(pose.translation, AXIS_STUDIO)
    assert "do not fit the axis-studio skeleton" in message
    assert "they fit the legacy skeleton: give --skeleton legacy" in message


async def test_bone_offsets_that_contradict_the_skeleton_warn_once():
    poses = legacy_poses()
    std = bone_offsets(LEGACY, bvh=True) * 100.0
    for p in poses:
        p.translation[1:] = std[1:]  # the offsets Axis Neuron sends with displacement
    async with Receiver(udp=("127.0.0.1", 0), format="bvh", skeleton="axis-studio") as rx:
        _send_poses(rx.bound_address, poses)
        await rx.wait_for_frames(len(poses), timeout=10)
        wrong = rx.stats()["receiver"]
    async with Receiver(udp=("127.0.0.1", 0), format="bvh-legacy") as rx:  # legacy by default
        _send_poses(rx.bound_address, poses, header="bvh-legacy")
        await rx.wait_for_frames(len(poses), timeout=10)
        right = rx.stats()["receiver"]
    assert wrong["notes"] == {"bvh-bone-offsets": 1}  # once per stream, not per frame
    assert "they fit the legacy skeleton" in wrong["note_messages"]["bvh-bone-offsets"]
    assert right["notes"] == {} and right["skeleton"] == "legacy"


async def test_nan_positions_of_a_stream_without_translation_are_said_once(tmp_path, capsys):
    poses = legacy_poses()
    async with Receiver(udp=("127.0.0.1", 0), format="bvh-legacy") as rx:
        sub = FrameRecords(rx.subscribe("ring"), skeleton=rx.skeleton)
        _send_poses(rx.bound_address, poses, header="bvh-legacy", with_disp=False)
        await rx.wait_for_frames(len(poses), timeout=10)
        records = await sub.read(len(poses), timeout=5)
        stats = rx.stats()
    assert np.isfinite(records["joint_posi"][:, 0]).all()
    assert np.isnan(records["joint_posi"][:, 1:]).all()  # what the note says
    assert np.isfinite(records["bone_quat"]).all()
    notes = stats["receiver"]["notes"]
    assert notes == {"bvh-no-joint-translation": 1}
    text = stats["receiver"]["note_messages"]["bvh-no-joint-translation"]
    assert "joint_posi NaN for every joint but Hips" in text
    out = io.StringIO()
    view = LiveView(out, tty=False, background=False)
    view.update(stats)
    view.update(stats)
    assert out.getvalue().count(text) == 1  # once in the live view
    out = io.StringIO()
    LiveView(out, tty=True, background=False).update(stats)
    assert out.getvalue().count(text) == 1
    # and info on a recording of it says so
    records["frame"] = np.arange(len(records))  # the legacy header has none
    write_csv(tmp_path / "rec.csv", records, skeleton=LEGACY)
    with McapWriter(tmp_path / "rec.mcap") as w:
        w.write(records)
    for name in ("rec.csv", "rec.mcap"):
        assert main(["info", str(tmp_path / name)]) == 0
        assert "positions  joint_posi NaN for every joint but Hips" in capsys.readouterr().err
        assert main(["info", str(tmp_path / name), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["joint_posi_segments"] == 1


# --- README ---------------------------------------------------------------------------------


def test_the_readme_fault_example_shows_the_faults_it_names(capsys):
    readme = (REPO / "README.md").read_text()
    line = next(ln for ln in readme.splitlines() if "--restart-every" in ln and
                ln.startswith("mocapstream replay"))
    argv = shlex.split(line.split("#")[0])[1:]
    named = re.findall(r"--(drop|reorder|duplicate|truncate|corrupt|restart-every)", line)
    assert main([*argv, "--max", "--udp", "127.0.0.1:9", "--json", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    counted = {"drop": "dropped", "reorder": "reordered", "duplicate": "duplicated",
               "truncate": "truncated", "corrupt": "corrupted", "restart-every": "restarts"}
    for name in named:
        assert summary["faults"][counted[name]] > 0, (name, summary["faults"])
    assert summary["expected"]["restarts"] == summary["faults"]["restarts"] > 0


@pytest.mark.parametrize(("skeleton", "fmt"), [("axis-studio", "bvh-string"), ("legacy", "bvh")])
async def test_records_go_out_with_the_skeleton_their_capture_states(tmp_path, skeleton, fmt):
    """A CSV's header names its segments: BVH from its records goes through that skeleton's
    tree, whatever the format's default is (bvh-string's is legacy, bvh's Axis Studio's)."""
    from mocapstream.replay import ReplayServer
    from mocapstream.synth import generate

    path = tmp_path / "take.csv"
    write_csv(path, generate(20, 60.0, seed=2), skeleton=skeleton)
    async with ReplayServer(path, udp=("127.0.0.1", 9), format=fmt, max_speed=True) as srv:
        await srv.wait_done(30)
        (sent,) = srv.sent_as()
    assert (sent["skeleton"], sent["skeleton_origin"]) == (skeleton, "the capture")

"""``mocapstream lsl`` as a lab runs it: the bundled capture replayed over UDP into the command, a
real pylsl inlet on loopback taking every frame (docs/LSL.md)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mocapstream.lsl.channels import Layout
from mocapstream.record import LOST_UNKNOWN

from .cli_helpers import ENV, free_port, start, wait_udp_bound
from .lsl_helpers import (
    CAPTURE_60,
    CAPTURE_240,
    capture_frames,
    desc_xml,
    open_inlet,
    pull,
    pylsl,
    resolve,
    udp_source_id,
)

LAYOUT = Layout.select()


def replay(port: int, *captures: object) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "mocapstream", "replay", *map(str, captures), "--udp",
         f"127.0.0.1:{port}", "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
    )


def stop(proc: subprocess.Popen) -> tuple[str, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    return out, err


def lsl_command(port: int, *extra: str) -> subprocess.Popen:
    proc = start("lsl", "--udp", f"127.0.0.1:{port}", "--wait-consumer", "60", "--quiet",
                 "--json", *extra)
    wait_udp_bound(port, proc)
    return proc


def test_every_frame_in_order_with_values_lost_flags_and_receive_stamps() -> None:
    expected = capture_frames(CAPTURE_240)
    port = free_port()
    proc = lsl_command(port)
    player = None
    try:
        t0 = pylsl.local_clock()
        player = replay(port, CAPTURE_240)
        inlet = open_inlet(resolve(udp_source_id(port)))
        samples, stamps = pull(inlet, len(expected), len(LAYOUT))
        t1 = pylsl.local_clock()
        assert player.wait(timeout=60) == 0
    finally:
        out, err = stop(proc)
        if player is not None and player.poll() is None:
            player.kill()
    assert len(samples) == len(expected)
    np.testing.assert_array_equal(samples, LAYOUT.to_samples(expected))  # float32, NaN equal
    back = LAYOUT.to_frames(samples)
    np.testing.assert_array_equal(back["frame"], expected["frame"])  # every frame, in order
    np.testing.assert_array_equal(back["lost"], expected["lost"])
    assert (expected["lost"] == 1).any() and not (back["lost"] == LOST_UNKNOWN).any()
    # stamped at receipt on LSL's clock: after the replay started, before the inlet had them,
    # in receive order
    assert t0 <= stamps[0] and stamps[-1] <= t1
    assert (np.diff(stamps) >= 0).all()
    from mocapstream.cli.report import validate

    summary = json.loads(out.strip().splitlines()[-1])
    assert validate(summary) == []
    assert summary["type"] == "summary" and summary["command"] == "lsl"
    assert summary["frames"] == summary["pushed"] == len(expected)
    assert summary["gaps"] == 0 and summary["dropped_by_outlet"] == 0
    assert summary["per_avatar"]["0"]["rate_hz"] == 240
    assert summary["clock"]["same_clock"] is True
    # liblsl's own log lines are kept off the CLI's stderr
    assert "INFO|" not in err and "api_config" not in err


def test_desc_names_every_channel_with_type_unit_and_the_skeleton() -> None:
    port = free_port()
    proc = lsl_command(port)
    player = None
    try:
        player = replay(port, CAPTURE_60)
        inlet = open_inlet(resolve(udp_source_id(port)))
        info = desc_xml(inlet)
        assert player.wait(timeout=60) == 0
    finally:
        stop(proc)
        if player is not None and player.poll() is None:
            player.kill()
    assert info.findtext("type") == "MoCap"
    assert info.findtext("channel_format") == "float32"
    assert int(info.findtext("channel_count")) == len(LAYOUT) == 59 * 21 + 2
    assert float(info.findtext("nominal_srate")) == 60
    channels = info.findall("desc/channels/channel")
    labels = [c.findtext("label") for c in channels]
    assert labels == list(LAYOUT.labels)
    by_label = {c.findtext("label"): c for c in channels}
    arm = by_label["RightForeArm_JointPosi_X"]
    assert (arm.findtext("type"), arm.findtext("unit"), arm.findtext("marker")) == (
        "PositionX", "metres", "RightForeArm")
    assert by_label["Hips_BoneQuat_W"].findtext("type") == "OrientationW"
    assert by_label["Hips_SensorGyro_Z"].findtext("unit") == "rad/s"
    assert by_label["Hips_SensorAcce_Y"].findtext("unit") == "m/s^2"
    assert by_label["LeftHand_Lost"].findtext("type") == "Lost"
    # the segment hierarchy and the rotation convention
    segs = {s.findtext("name"): s.findtext("parent")
            for s in info.findall("desc/setup/skeleton/segments/segment")}
    assert len(segs) == 59 and segs["Hips"] == "" and segs["RightForeArm"] == "RightArm"
    assert info.findtext("desc/setup/skeleton/name") == "axis-studio"
    assert info.findtext("desc/rotation/order") == "x,y,z,w"
    assert info.findtext("desc/mocapstream/avatar") == "0"


def test_a_restarted_outlet_keeps_its_source_id_and_the_inlet_reconnects() -> None:
    expected = capture_frames(CAPTURE_60)
    port = free_port()
    sid = udp_source_id(port)
    got = []
    inlet = None
    for _run in range(2):
        proc = lsl_command(port)
        player = None
        try:
            player = replay(port, CAPTURE_60)
            if inlet is None:
                inlet = open_inlet(resolve(sid))
            samples, _ = pull(inlet, len(expected), len(LAYOUT))
            got.append(samples)
            assert player.wait(timeout=60) == 0
        finally:
            out, _ = stop(proc)
            if player is not None and player.poll() is None:
                player.kill()
        assert json.loads(out.strip().splitlines()[-1])["per_avatar"]["0"]["source_id"] == sid
    for samples in got:  # the second run reached the first run's inlet: the same stream
        assert len(samples) == len(expected)
        np.testing.assert_array_equal(LAYOUT.to_frames(samples)["frame"], expected["frame"])


def test_two_avatars_give_two_outlets() -> None:
    expected = capture_frames(CAPTURE_60)
    port = free_port()
    proc = lsl_command(port, "--fields", "joint_posi,lost", "--segments", "Hips,RightHand")
    layout = Layout.select(["joint_posi", "lost"], ["Hips", "RightHand"])
    player = None
    try:
        player = replay(port, CAPTURE_60, CAPTURE_240)
        inlets = [open_inlet(resolve(udp_source_id(port, a, layout))) for a in (0, 1)]
        pulled = [pull(inlet, len(expected), len(layout)) for inlet in inlets]
        assert player.wait(timeout=60) == 0
    finally:
        out, _ = stop(proc)
        if player is not None and player.poll() is None:
            player.kill()
    assert layout.labels[:4] == ("Hips_Lost", "Hips_JointPosi_X", "Hips_JointPosi_Y",
                                 "Hips_JointPosi_Z")
    for avatar, (samples, _) in enumerate(pulled):
        frames = layout.to_frames(samples, avatar=avatar)
        want = capture_frames([CAPTURE_60, CAPTURE_240][avatar])
        np.testing.assert_array_equal(frames["frame"], want["frame"])
        np.testing.assert_array_equal(frames["joint_posi"][:, [0, 16]],
                                      want["joint_posi"][:, [0, 16]])
        assert np.isnan(frames["bone_quat"]).all()  # not carried: NaN, never 0
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["outlets"] == 2
    assert {p["source_id"] for p in summary["per_avatar"].values()} == {
        udp_source_id(port, 0, layout), udp_source_id(port, 1, layout)}


def test_gaps_are_counted_like_listen_and_nothing_else_is_lost() -> None:
    port = free_port()
    proc = lsl_command(port)
    try:
        player = subprocess.run(
            [sys.executable, "-m", "mocapstream", "replay", str(CAPTURE_240), "--udp",
             f"127.0.0.1:{port}", "--quiet", "--drop", "0.1", "--seed", "3", "--json"],
            capture_output=True, text=True, env=ENV, timeout=120,
        )
        assert player.returncode == 0, player.stderr
        sent = json.loads(player.stdout.strip().splitlines()[-1])
        # the outlet held what arrived until this inlet connected (--wait-consumer)
        inlet = open_inlet(resolve(udp_source_id(port)))
        samples, _ = pull(inlet, sent["frames_sent"], len(LAYOUT))
    finally:
        out, _ = stop(proc)
    numbers = LAYOUT.to_frames(samples)["frame"]
    assert len(numbers) == sent["frames_sent"] and (np.diff(numbers) > 0).all()
    missing = int(numbers[-1] - numbers[0] + 1 - len(numbers))
    summary = json.loads(out.strip().splitlines()[-1])
    assert sent["expected"]["gaps"] > 0
    assert summary["gaps"] == missing == sent["expected"]["gaps"]
    assert summary["frames"] == summary["pushed"] == sent["frames_sent"]
    assert summary["dropped_by_outlet"] == 0


@pytest.mark.parametrize("command", [["--help"], ["listen", "--help"], ["lsl", "--help"],
                                     ["info", str(CAPTURE_60)]])
def test_help_and_other_commands_work_without_pylsl(command: list[str]) -> None:
    proc = subprocess.run([sys.executable, "-c", BLOCKED, *command], capture_output=True,
                          text=True, env=ENV, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert ("usage" in proc.stdout) if "--help" in command else ("360" in proc.stderr)


def test_lsl_without_pylsl_is_a_one_line_hint() -> None:
    proc = subprocess.run([sys.executable, "-c", BLOCKED, "lsl", "--udp", "127.0.0.1:0"],
                          capture_output=True, text=True, env=ENV, timeout=60)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [
        "mocapstream lsl: mocapstream lsl needs pylsl: python3 -m pip install "
        "'mocapstream[lsl]'"]


# pylsl blocked as if not installed, then the CLI with the remaining arguments
BLOCKED = (
    "import sys; sys.modules['pylsl'] = None; sys.argv = ['mocapstream', *sys.argv[1:]]; "
    "from mocapstream.cli import main; raise SystemExit(main(sys.argv[1:]))"
)


def test_time_stamps_are_the_receive_stamps_exactly_and_unheard_frames_are_counted() -> None:
    from mocapstream.lsl.outlet import Outlets
    from mocapstream.record import empty_frames

    layout = Layout.select(["joint_posi"], ["Hips"])
    outlets = Outlets(layout, source="test-stamps", wire_format="calc", rate=240,
                      wait_consumer=0)
    try:
        frames = empty_frames(50, fill_nan=False)
        frames["frame"] = np.arange(50)
        base = time.monotonic_ns()
        frames["recv_mono_ns"] = base + np.arange(50) * 4_166_667 + 17  # not on a 1/240 grid
        outlets.push(frames[:10])  # nobody listens yet: pushed, and counted as unheard
        inlet = open_inlet(resolve(outlets.stats()["per_avatar"]["0"]["source_id"]))
        assert outlets.outlets()[0].wait_for_consumers(30)
        outlets.push(frames[10:])
        samples, stamps = pull(inlet, 40, len(layout))
        stats = outlets.stats()
    finally:
        outlets.close()
    assert stats["pushed"] == 50 and stats["pushed_without_consumer"] == 10
    assert stamps.tolist() == (frames["recv_mono_ns"][10:] / 1e9).tolist()
    assert layout.to_frames(samples)["frame"].tolist() == list(range(10, 50))


async def test_frames_a_slow_outlet_loses_are_counted_not_silent() -> None:
    """The receiver never waits for the outlet: a pusher further behind than ring + spill loses
    frames, and ``dropped_by_outlet`` says exactly how many."""
    import asyncio
    import threading

    from mocapstream import Receiver
    from mocapstream.cli.lsl import pump

    from .receiver_helpers import Sender, make_frames, packets

    class StuckOutlets:  # the first push blocks until released: liblsl stalled
        def __init__(self) -> None:
            self.release = threading.Event()
            self.entered = threading.Event()
            self.pushed = 0

        def push(self, frames: np.ndarray) -> None:
            self.entered.set()
            assert self.release.wait(60)
            self.pushed += len(frames)

        def poll(self) -> None:
            pass

    outlets = StuckOutlets()
    sent = make_frames(400)
    counts = {"frames": 0, "dropped_by_outlet": 0}
    stop, ended = asyncio.Event(), asyncio.Event()
    async with Receiver(udp=("127.0.0.1", 0), capacity=64, spill=64) as rx:
        sub = rx.subscribe(policy="block")
        task = asyncio.ensure_future(pump(sub, outlets, counts, stop, ended))
        with Sender(rx.bound_address) as tx:
            tx.send(*packets(sent[:1]))
            assert await asyncio.to_thread(outlets.entered.wait, 30)
            tx.send(*packets(sent[1:]))  # 399 more while the push is stuck: ring + spill = 128
            deadline = asyncio.get_running_loop().time() + 30
            while rx.stats()["receiver"]["frames"] < len(sent):
                assert asyncio.get_running_loop().time() < deadline, rx.stats()["receiver"]
                await asyncio.sleep(0.01)  # polling the receiver's count
        outlets.release.set()
        while counts["frames"] + counts["dropped_by_outlet"] < len(sent):
            await asyncio.sleep(0.01)  # polling the pump's counts (the test's timeout bounds it)
        stop.set()
        await asyncio.wait_for(task, 30)
    assert counts["dropped_by_outlet"] > 0
    assert counts["frames"] + counts["dropped_by_outlet"] == len(sent)
    assert outlets.pushed == counts["frames"]


def test_a_zeromq_source_on_this_machine_keeps_its_receive_stamps() -> None:
    import socket

    from mocapstream.lsl.outlet import source_id

    expected = capture_frames(CAPTURE_240)
    port, zport = free_port(), free_port(socket.SOCK_STREAM)
    url = f"tcp://127.0.0.1:{zport}"
    pub = start("publish", "--udp", f"127.0.0.1:{port}", "--bind", url, "--quiet")
    procs = [pub]
    try:
        wait_udp_bound(port, pub)
        lsl = start("lsl", "--zmq", url, "--quiet", "--json")
        procs.append(lsl)
        # a loop: frames published before the subscription connected are not the point here
        player = subprocess.Popen(
            [sys.executable, "-m", "mocapstream", "replay", str(CAPTURE_240), "--udp",
             f"127.0.0.1:{port}", "--quiet", "--loop"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
        procs.append(player)
        t0 = pylsl.local_clock()
        inlet = open_inlet(resolve(source_id(url, "mocapstream-zmq", 0, LAYOUT)))
        samples, stamps = pull(inlet, 200, len(LAYOUT))
        t1 = pylsl.local_clock()
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        outs = [p.communicate(timeout=60) for p in procs]
    assert len(samples) == 200
    frames = LAYOUT.to_frames(samples)
    assert (np.diff(frames["frame"]) == 1).all()
    want = LAYOUT.to_samples(expected[frames["frame"] % 360])  # the loop numbers on: values
    np.testing.assert_array_equal(samples[:, :-2], want[:, :-2])  # by frame number mod 360
    assert t0 <= stamps[0] and stamps[-1] <= t1 and (np.diff(stamps) >= 0).all()
    summary = json.loads(outs[1][0].strip().splitlines()[-1])
    assert summary["dropped_by_outlet"] == 0 and summary["pushed"] >= 200

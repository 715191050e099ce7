"""Replay server -> mocapstream.Receiver end to end, over UDP and TCP: values, and the receiver's
counters against what the server says it injected, exactly."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from mocapstream import Receiver
from mocapstream.codecs.bvh_convert import frames_to_poses
from mocapstream.replay import FaultConfig, ReplayServer
from mocapstream.skeleton import for_format
from mocapstream.synth import generate


def _stream(rx: Receiver, avatar: int = 0) -> dict:
    return rx.stats()["streams"][avatar]


async def _settle(rx: Receiver, n: int) -> None:
    await rx.wait_for_frames(n, timeout=10)


async def test_calc_over_udp_values_and_clean_counters():
    frames = generate(300, 240.0, seed=4)
    async with Receiver(udp=("127.0.0.1", 0), capacity=1024) as rx:
        async with ReplayServer(frames, udp=rx.bound_address, fps=480) as srv:
            s = await srv.wait_done(10)
        await _settle(rx, 300)
        got = rx.latest(300, avatar=0)
        st = _stream(rx)
    np.testing.assert_array_equal(got["frame"], frames["frame"])
    np.testing.assert_array_equal(got["lost"], frames["lost"])
    for name in ("sensor_quat", "sensor_gyro", "sensor_acce", "joint_velo", "joint_posi",
                 "bone_quat"):
        np.testing.assert_array_equal(got[name], frames[name])
    assert st["frames"] == s["frames_sent"] == 300
    assert st["gaps"] == st["duplicates"] == st["reordered"] == st["restarts"] == 0


@pytest.mark.parametrize("seed", [5, 21])
async def test_receiver_counts_exactly_what_was_injected(seed):
    frames = generate(1000, 60.0)
    cfg = FaultConfig(drop=0.03, duplicate=0.03, reorder=0.03, truncate=0.03, corrupt=0.03,
                      restart_every=400, seed=seed)
    async with Receiver(udp=("127.0.0.1", 0), capacity=4096) as rx:
        async with ReplayServer(frames, udp=rx.bound_address, fps=2000, faults=cfg) as srv:
            s = await srv.wait_done(10)
        f = s["faults"]
        await _settle(rx, s["frames_sent"] + f["duplicated"])
        st = _stream(rx)
        malformed = rx.stats()["receiver"]["malformed_total"]
    assert malformed == f["truncated"] + f["corrupted"]
    assert st["duplicates"] == f["duplicated"]
    assert st["reordered"] == f["reordered"]
    assert st["restarts"] == f["restarts"] == 2
    assert st["gaps"] == f["dropped"] + f["truncated"] + f["corrupted"]
    assert st["frames"] == s["frames_sent"] + f["duplicated"]
    assert min(f.values()) > 0


async def test_two_performers_over_tcp():
    a, b = generate(200, 60.0, seed=1), generate(200, 60.0, seed=2)
    async with ReplayServer([a, b], tcp_listen=("127.0.0.1", 0), fps=600,
                            wait_for_clients=1) as srv:
        async with Receiver(udp=None, tcp=srv.tcp_address, capacity=1024) as rx:
            s = await srv.wait_done(10)
            await _settle(rx, 400)
            for avatar, src in ((0, a), (1, b)):
                got = rx.latest(200, avatar=avatar)
                np.testing.assert_array_equal(got["frame"], src["frame"])
                np.testing.assert_array_equal(got["bone_quat"], src["bone_quat"])
                assert _stream(rx, avatar)["gaps"] == 0
    assert s["tcp"]["clients"][0]["dropped"] == 0


@pytest.mark.parametrize("fmt", ["bvh", "bvh-legacy", "bvh-string"])
async def test_records_as_bvh_go_through_bvh_convert(fmt):
    frames = generate(50, 60.0, seed=3)
    # each format's own skeleton on both ends: legacy for Axis Neuron's bvh-legacy, bvh-string
    poses = frames_to_poses(frames, skeleton=for_format(fmt))
    async with Receiver(udp=("127.0.0.1", 0), format=fmt) as rx:
        assert rx.skeleton is for_format(fmt)
        async with ReplayServer(frames, udp=rx.bound_address, format=fmt, fps=500) as srv:
            await srv.wait_done(10)
        await _settle(rx, 50)
        got = rx.latest(50, avatar=0)
    want_euler = np.stack([p.euler for p in poses])
    want_trans = np.stack([p.translation for p in poses])
    if fmt == "bvh-string":  # text: the shortest round-tripping form of each float32
        np.testing.assert_array_equal(got["euler"], want_euler)
    np.testing.assert_allclose(got["euler"], want_euler, atol=1e-6)
    np.testing.assert_allclose(got["translation"], want_trans, atol=1e-6)
    if fmt == "bvh":
        np.testing.assert_array_equal(got["frame"], frames["frame"])
    else:  # the legacy header and the text have no frame index: numbered by arrival
        np.testing.assert_array_equal(got["frame"], np.arange(50))


async def test_calc_legacy():
    frames = generate(40, 60.0, seed=3)
    async with Receiver(udp=("127.0.0.1", 0), format="calc-legacy") as rx:
        async with ReplayServer(frames, udp=rx.bound_address, format="calc-legacy",
                                fps=500) as srv:
            await srv.wait_done(10)
        await _settle(rx, 40)
        got = rx.latest(40, avatar=0)
    np.testing.assert_array_equal(got["frame"], frames["frame"])
    np.testing.assert_array_equal(got["joint_posi"], frames["joint_posi"])
    np.testing.assert_array_equal(got["bone_quat"], frames["bone_quat"])
    assert (got["lost"] == 255).all()  # that wire has no Lost


async def test_long_loop_keeps_numbers_increasing():
    frames = generate(25, 60.0)
    async with Receiver(udp=("127.0.0.1", 0)) as rx:
        async with ReplayServer(frames, udp=rx.bound_address, fps=1000, loop=True,
                                frames=100) as srv:
            s = await srv.wait_done(10)
        await _settle(rx, 100)
        st = _stream(rx)
    assert s["loops"] == 3  # times playback went back to the start: 4 passes
    assert st["frames"] == 100 and st["restarts"] == 0 and st["gaps"] == 0
    assert st["last_frame"] == 99


async def test_stop_early_leaves_nothing_running():
    frames = generate(10, 60.0)
    async with Receiver(udp=("127.0.0.1", 0)) as rx:
        srv = ReplayServer(frames, udp=rx.bound_address, fps=5, loop=True)
        async with srv:
            await rx.wait_for_frames(2, timeout=10)
        assert srv.done and srv.summary()["ended"] == "stopped"
        assert all(not t.is_alive() for t in srv._threads)
        await asyncio.sleep(0)


async def test_a_two_avatar_mcap_recording_replays_as_two_performers(tmp_path):
    from mocapstream.capture.mcap import McapWriter

    a, b = generate(120, 100.0, seed=1, avatar=3), generate(120, 100.0, seed=2, avatar=7)
    for f in (a, b):  # recorded at 100 Hz
        f["recv_mono_ns"] = 5 * 10**9 + np.arange(120) * 10_000_000
        f["recv_wall_ns"] = 1_700_000_000 * 10**9 + np.arange(120) * 10_000_000
    inter = np.empty(240, a.dtype)
    inter[0::2], inter[1::2] = a, b
    path = tmp_path / "session.mcap"
    with McapWriter(path) as w:
        w.write(inter)
    async with Receiver(udp=("127.0.0.1", 0)) as rx:
        async with ReplayServer(path, udp=rx.bound_address, speed=10) as srv:
            s = await srv.wait_done(10)
        await _settle(rx, 240)
        assert s["performers"] == 2 and s["rate_hz"] == 100.0 and s["rate_origin"] == "recv times"
        for avatar, src in ((0, a), (1, b)):  # avatars in ascending order of the recording's
            got = rx.latest(120, avatar=avatar)
            np.testing.assert_array_equal(got["frame"], src["frame"])
            np.testing.assert_array_equal(got["bone_quat"], src["bone_quat"])


def _unnumbered_mcap(path, n: int, rate_hz: float, seed: int = 0):
    """An MCAP as recorded before streams without a frame index were numbered by arrival:
    frame -1 in every record, the receive times of a ``rate_hz`` stream with jitter."""
    from mocapstream.capture.mcap import McapWriter

    frames = generate(n, rate_hz, seed=seed)
    rng = np.random.default_rng(seed)
    period = 1e9 / rate_hz
    t = 5_000_000_000 + np.arange(n) * period + rng.normal(0, 0.1 * period, n)
    frames["recv_mono_ns"] = np.sort(t).astype(np.int64)
    frames["recv_wall_ns"] = frames["recv_mono_ns"] + 1_760_000_000_000_000_000
    frames["frame"] = -1
    with McapWriter(path) as w:
        w.write(frames)
    return frames


@pytest.mark.parametrize("rate", [96.0, 125.0])
def test_a_capture_without_frame_numbers_takes_its_rate_from_receive_times(tmp_path, rate):
    from mocapstream.replay.sources import infer_rate, open_source

    frames = _unnumbered_mcap(tmp_path / "old.mcap", 64, rate)
    assert infer_rate(frames) == rate
    src = open_source(tmp_path / "old.mcap")
    try:
        assert (src.rate_hz, src.rate_origin) == (rate, "recv times")
    finally:
        src.close()


async def test_a_capture_without_frame_numbers_replays_numbered_at_its_rate(tmp_path):
    """Frame -1 in every record: the replay numbers them by position (FrameIndex 0, 1, 2, ...,
    never 4294967295 in every packet) at the rate of the receive times; nothing is counted."""
    n = 300
    frames = _unnumbered_mcap(tmp_path / "old.mcap", n, 96.0)
    async with Receiver(udp=("127.0.0.1", 0), capacity=1024) as rx:
        async with ReplayServer(tmp_path / "old.mcap", udp=rx.bound_address, speed=8) as srv:
            s = await srv.wait_done(20)
        await _settle(rx, n)
        got = rx.latest(n, avatar=0)
        st = _stream(rx)
    assert (s["rate_hz"], s["rate_origin"]) == (96.0, "recv times")
    assert s["frames_sent"] == st["frames"] == n
    np.testing.assert_array_equal(got["frame"], np.arange(n))
    np.testing.assert_array_equal(got["bone_quat"], frames["bone_quat"])
    assert st["duplicates"] == st["gaps"] == st["restarts"] == st["reordered"] == 0
    assert st["numbered"] is True and st["last_frame"] == n - 1


async def test_an_mcap_replays_with_its_recorded_avatar_names(tmp_path):
    from mocapstream.capture.mcap import McapWriter

    a, b = generate(20, 60.0, seed=1), generate(20, 60.0, seed=2, avatar=1)
    with McapWriter(tmp_path / "two.mcap") as w:
        w.set_name(0, "Alice")
        w.set_name(1, "Bob")
        w.write(a)
        w.write(b)
    with McapWriter(tmp_path / "one.mcap") as w:
        w.set_name(0, "Carol")
        w.write(a)
    async with Receiver(udp=("127.0.0.1", 0)) as rx:
        async with ReplayServer(tmp_path / "two.mcap", udp=rx.bound_address, fps=600) as srv:
            await srv.wait_done(10)
        await _settle(rx, 40)
        names = {k: s["name"] for k, s in rx.stats()["streams"].items()}
    assert names == {0: "Alice", 1: "Bob"}
    async with Receiver(udp=("127.0.0.1", 0)) as rx:
        async with ReplayServer(tmp_path / "one.mcap", udp=rx.bound_address, fps=600) as srv:
            await srv.wait_done(10)
        await _settle(rx, 20)
        assert _stream(rx)["name"] == "Carol"

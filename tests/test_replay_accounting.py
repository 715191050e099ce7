"""Exact accounting at the edges, end to end (replay server -> Receiver on loopback): the
receiver's counts equal what the replay injected, and always what its summary says a receiver
is expected to see (docs/RECEIVER.md, "Frame-number accounting")."""

from __future__ import annotations

import numpy as np
import pytest

from mocapstream import Receiver
from mocapstream.replay import FaultConfig, ReplayServer
from mocapstream.synth import generate

COUNTS = ("gaps", "duplicates", "reordered", "restarts")


async def _udp(capture: np.ndarray, cfg: FaultConfig, fps: float = 2000, **kw) -> tuple:
    async with Receiver(udp=("127.0.0.1", 0), capacity=8192) as rx:
        async with ReplayServer(capture, udp=rx.bound_address, fps=fps, faults=cfg, **kw) as srv:
            s = await srv.wait_done(30)
        await rx.wait_for_frames(s["frames_sent"] + s["faults"]["duplicated"], timeout=10)
        st = rx.stats()["streams"][0]
    return s, st


async def _tcp(frames: np.ndarray, cfg: FaultConfig, **kw) -> tuple:
    async with ReplayServer(frames, tcp_listen=("127.0.0.1", 0), fps=2000, faults=cfg,
                            wait_for_clients=1, **kw) as srv:
        async with Receiver(udp=None, tcp=srv.tcp_address, capacity=8192) as rx:
            s = await srv.wait_done(30)
            await rx.wait_for_frames(s["frames_sent"] + s["faults"]["duplicated"], timeout=10)
            st = rx.stats()["streams"][0]
            rs = rx.stats()["receiver"]
    assert s["tcp"]["clients"][0]["dropped"] == 0
    return s, st, rs


def _check(s: dict, st: dict, restarts: int) -> None:
    f = s["faults"]
    assert {k: st[k] for k in COUNTS} == s["expected"]
    assert st["gaps"] == f["dropped"] + f["truncated"] + f["corrupted"]
    assert st["duplicates"] == f["duplicated"]
    assert st["reordered"] == f["reordered"]
    assert st["restarts"] == restarts
    assert st["frames"] == s["frames_sent"] + f["duplicated"]


@pytest.mark.parametrize("seed", [3, 17])
async def test_restart_every_33_frames_or_fewer_is_counted_as_restarts(seed):
    frames = generate(1000, 60.0)
    cfg = FaultConfig(drop=0.04, duplicate=0.04, reorder=0.04, truncate=0.02, corrupt=0.02,
                      restart_every=20, seed=seed)
    s, st = await _udp(frames, cfg)
    f = s["faults"]
    assert f["restarts"] == 49 and min(f.values()) > 0
    _check(s, st, restarts=49)


@pytest.mark.parametrize("seed", [4, 9])
async def test_loop_restart_with_restart_every_counts_restarts_not_gaps(seed):
    frames = generate(200, 60.0)
    frames["frame"] += 5000  # a take that does not start at 0: a loop must not jump forward
    cfg = FaultConfig(drop=0.03, duplicate=0.03, reorder=0.03, restart_every=64, seed=seed)
    s, st = await _udp(frames, cfg, loop=True, loop_frames="restart", frames=1000)
    f = s["faults"]
    assert s["loops"] == 4
    # each pass: 5000.., then 0.. every 64 frames; each loop starts the counter at 0 again
    assert f["restarts"] == 4 * (199 // 64) + 3
    _check(s, st, restarts=f["restarts"] + s["loops"])


async def test_loop_restart_of_a_short_take_counts_one_restart_per_loop():
    frames = generate(20, 60.0)  # goes back 19 frames at each loop: within the reorder window
    s, st = await _udp(frames, FaultConfig(duplicate=0.05, seed=2), loop=True,
                       loop_frames="restart", frames=200)
    assert s["loops"] == 9
    _check(s, st, restarts=9)


@pytest.mark.parametrize("seed", [1, 6])
async def test_a_late_frame_after_a_burst_of_more_than_32_drops_is_reordered(seed):
    frames = generate(3000, 60.0)
    # every packet not dropped is held back and sent after the next: bursts of 33 drops and
    # more come up about 9 times in 3000 frames, each followed by a reorder
    cfg = FaultConfig(drop=0.9, reorder=0.1, seed=seed)
    s, st = await _udp(frames, cfg, fps=6000)
    assert s["faults"]["reordered"] > 100
    _check(s, st, restarts=0)


async def test_a_run_cut_right_after_a_short_restart_is_reported_as_a_receiver_sees_it():
    # restarts at frames 20 and 40; the run ends on frame 40: nothing says it was a restart
    # rather than a repeat of frame 0, so a receiver counts a duplicate, and so does "expected"
    s, st = await _udp(generate(41, 60.0), FaultConfig(restart_every=20))
    assert s["faults"]["restarts"] == 2
    assert s["expected"] == {"gaps": 0, "duplicates": 1, "reordered": 0, "restarts": 1}
    assert {k: st[k] for k in COUNTS} == s["expected"]


@pytest.mark.parametrize("seed", [5, 21])
async def test_tcp_truncated_frames_cost_themselves_only(seed):
    frames = generate(1000, 60.0)
    s, st, rs = await _tcp(frames, FaultConfig(truncate=0.1, seed=seed))
    f = s["faults"]
    assert f["truncated"] > 50
    assert st["gaps"] == f["truncated"] and st["gap_events"] <= f["truncated"]
    assert st["frames"] == s["frames_sent"] == 1000 - f["truncated"]
    assert "non-finite" not in rs["malformed"] and "bad-lost-word" not in rs["malformed"]
    _check(s, st, restarts=0)


@pytest.mark.parametrize("seed", [8, 30])
async def test_tcp_every_fault_counted_exactly(seed):
    frames = generate(1000, 60.0)
    cfg = FaultConfig(drop=0.03, duplicate=0.03, reorder=0.03, truncate=0.05, corrupt=0.03,
                      restart_every=25, seed=seed)
    s, st, _ = await _tcp(frames, cfg)
    assert min(s["faults"].values()) > 0
    _check(s, st, restarts=s["faults"]["restarts"])


async def test_formats_without_frame_numbers_expect_nothing():
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sink:
        sink.bind(("127.0.0.1", 0))
        for fmt, numbered in (("bvh-legacy", False), ("bvh-string", False), ("bvh", True)):
            async with ReplayServer(generate(5, 60.0), udp=sink.getsockname(), format=fmt,
                                    max_speed=True) as srv:
                s = await srv.wait_done(10)
            assert (s["expected"] is not None) == numbered, fmt

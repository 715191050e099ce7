"""The real Axis Neuron take as a live stream without frame indices, end to end: replay it as
``bvh-legacy`` and ``bvh-string`` -> receive and record to .csv, .csv.gz and .mcap -> replay each
recording -> receive. Every frame arrives exactly once, numbered (by arrival, then on the replayed
wire), no duplicate or gap is counted, and the take's rate (125 Hz) is kept.

The first replay runs at the take's own rate (about 17 s, both formats at once): the rate of the
recordings comes from their receive times. The recordings replay as Calc: records of a BVH stream
without displacement hold no joint position but the root's, which neither the BVH encoders nor a
Calc field mask take yet. The live BVH hop relies on the defaults: Axis Neuron's formats choose
the legacy skeleton by themselves (``skeleton.for_format``); the Calc hop, whose default is Axis
Studio's, is given the recording's (``LEGACY``).
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from mocapstream import Receiver
from mocapstream.capture.csv import read_csv
from mocapstream.capture.mcap import open_mcap
from mocapstream.capture.pose_records import FrameRecords
from mocapstream.capture.recorder import open_sink, record, source_names
from mocapstream.record import concat
from mocapstream.replay import ReplayServer
from mocapstream.skeleton import LEGACY

LOCAL = ("127.0.0.1", 0)
FORMATS = ("bvh-legacy", "bvh-string")
N = 2156  # frames in the take
EXTS = (".csv", ".csv.gz", ".mcap")


def _out(tmp: Path, fmt: str, ext: str) -> Path:
    # A CSV holds no receive times: its rate comes from a rate in its name (README's rule)
    return tmp / (f"{fmt}-125hz{ext}" if ext != ".mcap" else f"{fmt}{ext}")


async def _record_take(take: Path, fmt: str, tmp: Path) -> tuple[dict, dict]:
    """Replay the take live as ``fmt`` into a receiver that records it to every format."""
    outs = {ext: _out(tmp, fmt, ext) for ext in EXTS}
    async with Receiver(udp=LOCAL, format=fmt, capacity=4096) as rx:  # the format's skeleton
        assert rx.stats()["receiver"]["skeleton"] == LEGACY.name
        tasks = []
        for path in outs.values():
            sub = FrameRecords(rx.subscribe("block"))  # the receiver's skeleton
            assert sub.skeleton is LEGACY
            sink = open_sink(path, names=lambda rx=rx: source_names(rx.stats()),
                             skeleton=LEGACY)
            tasks.append(asyncio.create_task(record(sub, sink, frames=N, flush_interval=0.5)))
        async with ReplayServer(take, udp=rx.bound_address, format=fmt) as srv:
            sent = await srv.wait_done(120)
            assert [a["skeleton"] for a in srv.sent_as()] == [LEGACY.name]
        summaries = await asyncio.wait_for(asyncio.gather(*tasks), 60)
        stream = rx.stats()["streams"][0]
    assert sent["frames_sent"] == N and sent["rate_hz"] == 125.0
    assert stream["frames"] == N and stream["frame_numbers"] == "arrival"
    assert stream["duplicates"] == stream["gaps"] == 0
    for s in summaries:
        assert s["frames_written"] == N
    return outs, stream


async def _replay(path: Path, fmt: str = "calc") -> tuple[dict, dict, np.ndarray]:
    async with Receiver(udp=LOCAL, format=fmt, skeleton=LEGACY, capacity=4096) as rx:
        async with ReplayServer(path, udp=rx.bound_address, format=fmt, skeleton=LEGACY,
                                speed=25) as srv:
            sent = await srv.wait_done(60)
        await rx.wait_for_frames(N, timeout=30)
        got = rx.latest(N, avatar=0)
        stream = rx.stats()["streams"][0]
    return sent, stream, got


def _recorded(path: Path) -> np.ndarray:
    if path.suffix == ".mcap":
        return concat(list(open_mcap(path).batches()))
    return concat(list(read_csv(path)))


async def test_real_take_without_frame_indices_records_and_replays_exactly(
    realdata_dir: Path, tmp_path: Path
) -> None:
    take = realdata_dir / "axis-neuron-legacy-take.bvh.gz"
    hops = await asyncio.gather(*(_record_take(take, fmt, tmp_path) for fmt in FORMATS))
    for outs, _ in hops:
        for ext, path in outs.items():
            rec = _recorded(path)
            assert len(rec) == N, path
            np.testing.assert_array_equal(rec["frame"], np.arange(N))
            sent, stream, got = await _replay(path)
            assert sent["frames_sent"] == N and stream["frames"] == N, path
            # its rate kept: from the receive times (MCAP; a median, so the live hop's jitter
            # does not show) or from the CSV's name
            origin = "recv times" if ext == ".mcap" else "file name"
            assert sent["rate_origin"] == origin, path
            assert sent["rate_hz"] == pytest.approx(125.0, rel=0.01), path
            assert stream["duplicates"] == stream["gaps"] == stream["restarts"] == 0, path
            assert stream["frame_numbers"] == "sender" and stream["numbered"] is True, path
            assert stream["last_frame"] == N - 1, path
            np.testing.assert_array_equal(got["frame"], np.arange(N))
            # the motion, exactly (the root's position alone does not go out as Calc yet)
            np.testing.assert_array_equal(got["bone_quat"], rec["bone_quat"], err_msg=str(path))


async def test_a_conversion_of_the_take_replays_as_bvh_at_its_rate(
    realdata_dir: Path, tmp_path: Path
) -> None:
    """A BVH file converted to MCAP holds no positions but the root's and no receive times: it
    replays as a BVH stream without displacement again, at the rate the file stated."""
    from mocapstream.cli.convert import convert

    take = realdata_dir / "axis-neuron-legacy-take.bvh.gz"
    out = tmp_path / "take.mcap"
    assert convert(str(take), str(out))["frames"] == N
    async with Receiver(udp=LOCAL, format="bvh-legacy", capacity=4096) as rx:
        async with ReplayServer(out, udp=rx.bound_address, format="bvh-legacy",
                                max_speed=True) as srv:
            sent = await srv.wait_done(60)
        await rx.wait_for_frames(N, timeout=30)
        stream = rx.stats()["streams"][0]
    assert (sent["rate_hz"], sent["rate_origin"]) == (125.0, "recorded rate")
    assert sent["frames_sent"] == stream["frames"] == N
    assert stream["duplicates"] == stream["gaps"] == 0

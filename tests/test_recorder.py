"""The recorder: a writer thread behind a bounded queue, nothing dropped, errors surfaced."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

from mocapstream.capture.mcap import open_mcap, read_mcap
from mocapstream.capture.recorder import (
    McapSink,
    RecorderError,
    avatar_path,
    open_sink,
    output_format,
    record,
    source_names,
    source_summary,
)
from mocapstream.record import FRAME_DTYPE, concat, empty_frames
from mocapstream.zmq import Publisher, subscribe


def frames(n: int, avatar: int = 0, start: int = 0) -> np.ndarray:
    f = empty_frames(n)
    f["frame"] = np.arange(start, start + n)
    f["avatar"] = avatar
    f["recv_wall_ns"] = 1_760_000_000_000_000_000 + f["frame"] * 1000
    f["joint_posi"] = f["frame"][:, None, None] * 0.25
    return f


class ListSource:
    """An in-memory source with the subscription's read() contract."""

    def __init__(self, batches: list[np.ndarray]) -> None:
        self.batches = list(batches)

    async def read(self, n: int = 1024, timeout: float | None = None) -> np.ndarray:
        await asyncio.sleep(0)
        if not self.batches:
            return np.empty(0, FRAME_DTYPE)
        b = self.batches[0]
        if len(b) > n:
            self.batches[0] = b[n:]
            return b[:n]
        self.batches.pop(0)
        return b


class SlowSink:
    def __init__(self, delay: float = 0.002, fail_after: int | None = None) -> None:
        self.got: list[np.ndarray] = []
        self.delay = delay
        self.fail_after = fail_after
        self.flushes = 0
        self.closed_with: dict | None = None
        self.thread_ids: set[int] = set()

    def write(self, f: np.ndarray) -> None:
        self.thread_ids.add(threading.get_ident())
        time.sleep(self.delay)
        if self.fail_after is not None and sum(map(len, self.got)) >= self.fail_after:
            raise OSError(28, "No space left on device")
        self.got.append(f.copy())

    def flush(self) -> None:
        self.flushes += 1

    def close(self, summary: dict) -> None:
        self.closed_with = summary

    def files(self) -> dict[int, str]:
        return {}


async def test_slow_disk_backpressure_loses_nothing() -> None:
    src = ListSource([frames(37, start=i * 37) for i in range(60)])
    sink = SlowSink()
    summary = await record(src, sink, max_queue_frames=100, batch=50)
    got = concat(sink.got)
    assert got["frame"].tolist() == list(range(60 * 37))
    assert summary["frames_written"] == 60 * 37 and summary["stop_reason"] == "source closed"
    assert summary["disk_backpressure_waits"] > 0  # the queue did fill, and nothing was lost
    assert summary["max_queued_frames"] <= 100 + 50
    assert threading.get_ident() not in sink.thread_ids  # written off the event loop
    assert sink.closed_with == summary


async def test_frame_limit_is_exact() -> None:
    src = ListSource([frames(1000)])
    sink = SlowSink(delay=0)
    summary = await record(src, sink, frames=123, batch=50)
    assert len(concat(sink.got)) == 123 and summary["stop_reason"] == "frame count reached"


async def test_writer_error_stops_the_recording() -> None:
    src = ListSource([frames(10, start=i * 10) for i in range(1000)])
    with pytest.raises(RecorderError, match="No space left"):
        await record(src, SlowSink(delay=0, fail_after=50), batch=10)


def test_output_naming() -> None:
    from pathlib import Path

    assert output_format("a/take.csv.gz") == "csv" and output_format("x.MCAP") == "mcap"
    with pytest.raises(ValueError):
        output_format("x.txt")
    assert avatar_path(Path("d/take.csv.gz"), 3) == Path("d/take.avatar3.csv.gz")
    assert avatar_path(Path("take.csv"), 1) == Path("take.avatar1.csv")


def test_existing_output_is_refused(tmp_path) -> None:
    out = tmp_path / "x.mcap"
    out.write_bytes(b"keep")
    with pytest.raises(FileExistsError):
        open_sink(out)
    assert out.read_bytes() == b"keep"


async def test_records_a_zeromq_stream_to_mcap(tmp_path) -> None:
    out = tmp_path / "take.mcap"
    pub = Publisher("tcp://127.0.0.1:*")
    sub = subscribe(pub.endpoint)
    assert pub.wait_for_subscriber(5)
    sink = McapSink(out, metadata={"source": pub.endpoint}, names=lambda: source_names(sub.stats()))
    task = asyncio.create_task(
        record(sub, sink, frames=600, summary_extra=lambda: source_summary(sub.stats()))
    )
    for i in range(0, 300, 30):
        pub.publish(frames(30, avatar=0, start=i), name="Ann")
        pub.publish(frames(30, avatar=1, start=i), name="Ben")
        await asyncio.sleep(0.001)
    summary = await asyncio.wait_for(task, 20)
    sub.close()
    pub.close(0)
    assert summary["frames_written"] == 600 and summary["gaps"] == 0
    assert summary["per_avatar"]["1"]["frames"] == 300
    assert summary["per_avatar"]["1"]["name"] == "Ben"
    cap = open_mcap(out)
    got = concat(cap.batches())
    assert cap.closed
    for a in (0, 1):
        g = got[got["avatar"] == a]
        assert g["frame"].tolist() == list(range(300))
        np.testing.assert_array_equal(g["joint_posi"], frames(300, a)["joint_posi"])
    assert {c.name for c in cap.channels.values()} == {"Ann", "Ben"}
    assert cap.metadata["mocapstream.summary"]["frames_written"] == "600"


async def record_replay(capture, out, n: int) -> dict:
    """Replay ``capture`` over real UDP into a Receiver and record it with the block policy."""
    from mocapstream import Receiver, ReplayServer

    async with Receiver(udp=("127.0.0.1", 0)) as rx:
        sub = rx.subscribe(policy="block")
        sink = open_sink(out, names=lambda: source_names(rx.stats()))
        task = asyncio.create_task(
            record(sub, sink, frames=n, summary_extra=lambda: source_summary(rx.stats()))
        )
        async with ReplayServer(capture, udp=rx.bound_address, fps=1000.0) as server:
            await server.wait_done(timeout=60)
        return await asyncio.wait_for(task, 30)


async def test_replaying_a_recording_and_recording_again_gives_the_same_frames(tmp_path) -> None:
    from mocapstream.synth import generate

    n = 600
    source = generate(n, 240.0, seed=3)
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"
    s1 = await record_replay(source, first, n)
    s2 = await record_replay(first, second, n)
    assert s1["frames_written"] == s2["frames_written"] == n
    assert s1["gaps"] == s2["gaps"] == 0
    a, b = concat(read_mcap(first)), concat(read_mcap(second))
    for name in FRAME_DTYPE.names:
        if name in ("recv_mono_ns", "recv_wall_ns"):
            assert np.all(a[name] > 0) and np.all(b[name] > 0)  # stamped on arrival
            continue
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
        if name != "lost":
            np.testing.assert_array_equal(a[name], source[name], err_msg=name)


async def test_disk_too_slow_is_loud_and_counts_what_the_receiver_skipped(caplog) -> None:
    from mocapstream import Receiver, ReplayServer
    from mocapstream.synth import generate

    sink = SlowSink(delay=0.02)  # a "disk" of about 50 writes a second
    n = 3000
    stop = asyncio.Event()
    async with Receiver(udp=("127.0.0.1", 0), capacity=64, spill=64) as rx:
        sub = rx.subscribe(policy="block")
        task = asyncio.create_task(record(sub, sink, max_queue_frames=64, batch=16, stop=stop))
        async with ReplayServer(generate(n, 240.0), udp=rx.bound_address, fps=3000.0) as server:
            await server.wait_done(timeout=30)
        await rx.wait_for_frames(n, timeout=10)
        deadline = time.monotonic() + 60
        while sub.available() and time.monotonic() < deadline:  # the recorder catches up
            await asyncio.sleep(0.05)
        stop.set()
        summary = await asyncio.wait_for(task, 60)
    written = concat(sink.got)
    assert summary["skipped_by_receiver"] > 0
    assert summary["frames_written"] + summary["skipped_by_receiver"] == n  # all accounted for
    assert len(written) == summary["frames_written"]
    assert np.all(np.diff(written["frame"]) > 0)  # in order, none twice
    assert any("LOST" in r.getMessage() for r in caplog.records if r.levelname == "ERROR")


async def test_a_source_error_still_closes_the_file(tmp_path) -> None:
    class Failing(ListSource):
        async def read(self, n: int = 1024, timeout: float | None = None) -> np.ndarray:
            if not self.batches:
                raise RuntimeError("source broke")
            return await super().read(n, timeout)

    out = tmp_path / "x.mcap"
    with pytest.raises(RuntimeError, match="source broke"):
        await record(Failing([frames(50)]), open_sink(out))
    cap = open_mcap(out)
    assert len(concat(cap.batches())) == 50 and cap.closed is True
    assert "source broke" in cap.metadata["mocapstream.summary"]["stop_reason"]

"""Long recordings: progress lines, the default name, files split by duration and by size (each
complete alone, no frame lost or written twice across them)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from mocapstream.capture.csv import read_csv
from mocapstream.capture.mcap import open_mcap, read_mcap
from mocapstream.record import concat
from mocapstream.zmq import Publisher

from .test_cli_record import check_values, frames, wait_for_recorder


@pytest.fixture
def pub():
    p = Publisher("tcp://127.0.0.1:*")
    yield p
    p.close(0)


def recorder(*args: str, cwd: Path | None = None, stderr: int | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "mocapstream", "record", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE if stderr is None else stderr,
        cwd=cwd,
    )


def record_all(pub: Publisher, sent: list[np.ndarray], *args: str, cwd: Path | None = None
               ) -> tuple[dict, str]:
    """Run ``record`` until it has every frame of ``sent`` (``--frames``); its summary and
    stderr."""
    total = sum(len(b) for b in sent)
    proc = recorder("--zmq", pub.endpoint, "--frames", str(total), "--json", *args, cwd=cwd)
    try:
        wait_for_recorder(pub, proc)
        for b in sent:
            pub.publish(b)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0, stderr
    return json.loads(stdout), stderr.decode()


def strict_mcap(path: Path) -> np.ndarray:
    """Every frame of a closed, undamaged MCAP; any warning fails."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cap = open_mcap(path)
        got = concat(cap.batches(strict=True))
    assert cap.closed is True and cap.damage == [] and cap.data_crc == "ok"
    return got


def strict_csv(path: Path) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return concat(list(read_csv(path)))


def test_split_by_duration_cuts_at_each_second_of_receive_time(tmp_path, pub) -> None:
    # 1000 frames at 240 Hz of receive time (frames() spaces recv_wall_ns 4.1667 ms apart)
    sent = [frames(100, start=i) for i in range(0, 1000, 100)]
    out = tmp_path / "take.mcap"
    summary, stderr = record_all(pub, sent, "--out", str(out), "--split-duration", "1")
    names = [f"take_{k:04d}.mcap" for k in range(1, 6)]
    assert [Path(f["path"]).name for f in summary["files"]] == names
    assert sorted(p.name for p in tmp_path.iterdir()) == names  # nothing else, no take.mcap
    parts = [strict_mcap(tmp_path / n) for n in names]
    # slot k holds the frames received in [k s, k+1 s) after the first: 240 each (4.1667 ms)
    assert [len(p) for p in parts] == [240, 240, 240, 240, 40]
    assert [f["frames"] for f in summary["files"]] == [240, 240, 240, 240, 40]
    got = concat(parts)
    assert got["frame"].tolist() == list(range(1000))  # none lost, none twice
    check_values(got)
    for k, n in enumerate(names, 1):
        cap = open_mcap(tmp_path / n)
        list(cap.batches())
        assert cap.session["split_part"] == str(k) and cap.session["source"] == pub.endpoint
    assert summary["frames_written"] == 1000 and summary["out"] == str(out)
    assert "take_0001.mcap" in stderr


def test_split_by_size_mcap_parts_hold_the_size(tmp_path, pub) -> None:
    sent = [frames(50, start=i) for i in range(0, 1000, 50)]
    out = tmp_path / "big.mcap"
    summary, _ = record_all(pub, sent, "--out", str(out), "--split-size", "0.5")
    paths = [Path(f["path"]) for f in summary["files"]]
    assert len(paths) >= 9  # 1000 frames of 4.8 kB: 4.8 MB in parts of 0.5 MB
    assert paths == [tmp_path / f"big_{k:04d}.mcap" for k in range(1, len(paths) + 1)]
    for p in paths[:-1]:  # each closes within a few frames (and its footer) of the size
        assert abs(p.stat().st_size - 500_000) < 20_000, (p, p.stat().st_size)
    got = concat([strict_mcap(p) for p in paths])
    assert got["frame"].tolist() == list(range(1000))
    check_values(got)


def test_split_by_size_csv_every_avatar_splits_at_the_same_frame(tmp_path, pub) -> None:
    # two performers, 20 frames of one then 20 of the other: a0 f0-19, a1 f0-19, a0 f20-39...
    sent = [frames(20, start=s, avatar=a) for s in range(0, 300, 20) for a in (0, 1)]

    def position(avatar: int, frame: int) -> int:  # where the frame is in the stream
        return frame // 20 * 40 + avatar * 20 + frame % 20

    out = tmp_path / "duo.csv"
    summary, _ = record_all(pub, sent, "--out", str(out), "--split-size", "0.4")
    files = summary["files"]
    parts = sorted({re.match(r"duo_(\d{4})", Path(f["path"]).name).group(1) for f in files})
    assert len(parts) >= 3
    last_position = -1
    for k in parts:  # every part holds one run of the stream, after the previous part's
        # a part where an avatar sent nothing has no file for it
        a0, a1 = (strict_csv(p) if p.exists() else frames(0)
                  for p in (tmp_path / f"duo_{k}.csv", tmp_path / f"duo_{k}.avatar1.csv"))
        positions = sorted([position(0, f) for f in a0["frame"].tolist()]
                           + [position(1, f) for f in a1["frame"].tolist()])
        assert positions == list(range(positions[0], positions[-1] + 1))
        assert positions[0] == last_position + 1
        last_position = positions[-1]
        if k != parts[-1]:
            size = sum((tmp_path / f"duo_{k}{s}.csv").stat().st_size for s in ("", ".avatar1"))
            assert abs(size - 400_000) < 40_000, size
    assert last_position == 599
    for avatar, suffix in ((0, ""), (1, ".avatar1")):
        got = concat([strict_csv(p) for k in parts
                      if (p := tmp_path / f"duo_{k}{suffix}.csv").exists()])
        assert got["frame"].tolist() == list(range(300)), avatar
        np.testing.assert_array_equal(got["joint_posi"], frames(300)["joint_posi"])


def test_without_out_a_time_stamped_mcap_in_the_current_directory(tmp_path, pub) -> None:
    before = time.strftime("%Y%m%d-%H%M%S")
    summary, stderr = record_all(pub, [frames(120)], cwd=tmp_path)
    after = time.strftime("%Y%m%d-%H%M%S")
    (made,) = tmp_path.iterdir()
    m = re.fullmatch(r"mocapstream-(\d{8}-\d{6})\.mcap", made.name)
    assert m and before <= m.group(1) <= after, made.name
    assert summary["out"] == made.name and summary["format"] == "mcap"
    assert summary["files"] == [{"path": made.name, "frames": 120}]
    assert stderr.splitlines()[0].endswith(f"-> {made.name}")
    got = strict_mcap(made)
    assert got["frame"].tolist() == list(range(120))


def test_default_name_does_not_reuse_a_name(tmp_path) -> None:
    from mocapstream.capture.split import default_name

    now = time.mktime((2026, 12, 17, 1, 2, 3, 0, 0, -1))
    first = default_name(tmp_path, now=now)
    assert first == tmp_path / "mocapstream-20261217-010203.mcap"
    first.write_bytes(b"")
    assert default_name(tmp_path, now=now) == tmp_path / "mocapstream-20261217-010203-2.mcap"
    (tmp_path / "mocapstream-20261217-010204_0001.mcap").write_bytes(b"")
    later = default_name(tmp_path, now=now + 1, split=True)
    assert later == tmp_path / "mocapstream-20261217-010204-2.mcap"


def test_split_refuses_existing_parts(tmp_path, pub) -> None:
    (tmp_path / "take_0003.mcap").write_bytes(b"keep")
    r = subprocess.run(
        [sys.executable, "-m", "mocapstream", "record", "--zmq", pub.endpoint,
         "--out", str(tmp_path / "take.mcap"), "--split-duration", "5"],
        capture_output=True, text=True, timeout=30,
    )
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        f"mocapstream record: {tmp_path / 'take_0003.mcap'} exists (pass --overwrite to "
        "replace it)"
    ]
    assert (tmp_path / "take_0003.mcap").read_bytes() == b"keep"


class Lines:
    """Reads a stream in a thread; ``wait_for(regex)`` waits (with a timeout) for a match."""

    def __init__(self, stream, split: bytes = b"\n") -> None:
        self.text = b""
        self._cv = threading.Condition()
        self._stream = stream
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        while True:
            try:
                data = os.read(self._stream, 65536) if isinstance(self._stream, int) \
                    else self._stream.read1(65536)
            except OSError:
                data = b""
            with self._cv:
                if not data:
                    self._cv.notify_all()
                    return
                self.text += data
                self._cv.notify_all()

    def wait_for(self, pattern: bytes, timeout: float = 30) -> re.Match:
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                m = re.search(pattern, self.text)
                if m:
                    return m
                left = deadline - time.monotonic()
                assert left > 0, f"no {pattern!r} in {self.text!r}"
                self._cv.wait(left)


def test_progress_off_a_terminal_is_a_periodic_plain_line(tmp_path, pub) -> None:
    out = tmp_path / "p.mcap"
    proc = recorder("--zmq", pub.endpoint, "--out", str(out), "--progress-interval", "0.2")
    try:
        err = Lines(proc.stderr)
        wait_for_recorder(pub, proc)
        pub.publish(frames(300))
        # a line that counts all 300 frames comes within one interval of their arrival
        m = err.wait_for(rb"\nrecording: 300 frames  ([\d.,]+|-) frames/s  gaps (\d+)\n")
        assert m.group(2) == b"0"
        proc.terminate()
        proc.wait(30)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0
    assert b"\r" not in err.text and b"\x1b" not in err.text
    assert len(strict_mcap(out)) == 300


def test_progress_on_a_terminal_is_redrawn_in_place(tmp_path, pub) -> None:
    master, slave = os.openpty()
    out = tmp_path / "t.mcap"
    proc = recorder("--zmq", pub.endpoint, "--out", str(out), stderr=slave)
    os.close(slave)
    try:
        err = Lines(master)
        wait_for_recorder(pub, proc)
        pub.publish(frames(200))
        err.wait_for(rb"\r\x1b\[Krecording: 200 frames  ([\d.,]+|-) frames/s  gaps 0")
        proc.terminate()
        proc.wait(30)
        err.wait_for(rb"recorded 200 frames")
    finally:
        proc.kill()
        proc.wait()
        os.close(master)
    assert proc.returncode == 0
    # the redrawn line is ended before the summary starts
    assert re.search(rb"gaps 0\r?\nrecorded 200 frames", err.text), err.text


def test_progress_line_rules() -> None:
    import io

    from mocapstream.live.progress import ProgressLine, RateMeter, duration_text

    now = [100.0]
    tty = io.StringIO()
    line = ProgressLine(tty, tty=True, background=False, clock=lambda: now[0])
    assert line.update(lambda: "a")  # a terminal shows the state at once
    now[0] += 0.1
    assert not line.update(lambda: "b")  # at most 4 redraws a second
    now[0] += 0.2
    assert line.update(lambda: "c")
    line.close()
    assert tty.getvalue() == "\r\x1b[Ka\r\x1b[Kc\n"
    plain = io.StringIO()
    line = ProgressLine(plain, tty=False, interval=5, background=False, clock=lambda: now[0])
    assert not line.update(lambda: "x")  # off a terminal: the first line after an interval
    now[0] += 5
    assert line.update(lambda: "y")
    line.close()
    assert plain.getvalue() == "y\n"
    off = ProgressLine(io.StringIO(), tty=False, interval=0, background=False)
    assert not off.enabled and not off.update(lambda: "z")
    meter = RateMeter(clock=lambda: now[0])
    assert meter.add(0) is None
    now[0] += 1
    assert meter.add(240) == 240
    assert duration_text(None) == "-" and duration_text(12.34) == "12.3 s"
    assert duration_text(125) == "2:05" and duration_text(3723) == "1:02:03"


def test_split_sink_never_splits_an_empty_part(tmp_path) -> None:
    """A silence longer than the split duration opens no empty file."""
    from mocapstream.capture.recorder import open_sink

    sink = open_sink(tmp_path / "s.mcap", split_duration=1.0)
    f = frames(10)
    f["recv_wall_ns"] = 1_000_000_000_000 + np.array([0, 1, 2, 5, 5, 6, 7, 30, 31, 32]) * 10**9 // 2
    sink.write(f[:4])
    sink.write(f[4:])
    sink.close({})
    got = [read_mcap(tmp_path / f"s_{k:04d}.mcap") for k in range(1, 7)]
    assert sink.parts == 6
    assert [concat(list(g))["frame"].tolist() for g in got] == [
        [0, 1], [2], [3, 4], [5, 6], [7, 8], [9]
    ]
    assert not (tmp_path / "s_0007.mcap").exists()


async def test_split_recording_of_a_replayed_udp_stream(tmp_path) -> None:
    """Receive times from a real receiver: the parts put together are the stream sent."""
    import asyncio
    import socket

    from mocapstream import ReplayServer
    from mocapstream.synth import generate

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "udp.mcap"
    proc = recorder("--udp", f"127.0.0.1:{port}", "--out", str(out), "--frames", "480",
                    "--split-duration", "0.5", "--json")
    source = generate(480, 240.0, seed=3)
    try:
        line = await asyncio.wait_for(asyncio.to_thread(proc.stderr.readline), 30)
        assert b"udp_0001.mcap" in line, line
        async with ReplayServer(source, udp=("127.0.0.1", port), fps=480.0) as server:
            await server.wait_done(timeout=30)
        stdout, stderr = await asyncio.to_thread(proc.communicate, timeout=30)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout)
    paths = [Path(f["path"]) for f in summary["files"]]
    assert paths == [tmp_path / f"udp_{k:04d}.mcap" for k in range(1, len(paths) + 1)]
    parts = [strict_mcap(p) for p in paths]
    for k in range(1, len(parts)):  # consecutive slots of receive time
        assert parts[k - 1]["recv_wall_ns"].max() <= parts[k]["recv_wall_ns"].min()
    got = concat(parts)
    np.testing.assert_array_equal(got["frame"], source["frame"])
    np.testing.assert_array_equal(got["bone_quat"], source["bone_quat"])

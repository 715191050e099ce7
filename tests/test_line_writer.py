"""The receiver never waits for its own output: view lines are written by a thread; what the
consumer does not take in time is dropped and counted, frames never."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import select
import subprocess
import sys
import termios
import threading
import time

import pytest

from mocapstream.live.line_writer import LineWriter
from mocapstream.live.view import LiveView, output_report

from .cli_helpers import ENV, free_port, wait_udp_bound
from .receiver_helpers import Sender, make_frames, packets

linux_only = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="pipe sizes and /proc/net/udp are Linux's"
)


class BlockingFile:
    """A text file whose write waits until ``release`` is set: a consumer that stopped reading."""

    def __init__(self) -> None:
        self.entered = threading.Event()  # a write has started (and waits)
        self.release = threading.Event()
        self.texts: list[str] = []

    def write(self, text: str) -> int:
        self.entered.set()
        assert self.release.wait(30)
        self.texts.append(text)
        return len(text)

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return False


def test_writer_queues_what_it_can_and_counts_the_rest_exactly() -> None:
    out = BlockingFile()
    w = LineWriter(out, max_pending=2)
    assert w.write("a\n")
    assert out.entered.wait(30)  # the thread holds "a" and is blocked in write
    assert w.write("b\n") and w.write("c\n")  # queued behind it
    assert not w.write("d\n") and not w.write("e\n") and not w.write("f\n")
    assert w.dropped == 3 and w.written == 0
    out.release.set()
    assert w.close("final\n", timeout=30)
    assert out.texts == ["a\n", "b\n", "c\n", "final\n"]
    assert w.dropped == 3 and w.written == 4


def test_close_gives_up_after_its_timeout_on_a_pipe_nobody_reads() -> None:
    r, wfd = os.pipe()
    try:
        filled = fill_pipe(wfd)
        with os.fdopen(wfd, "w", closefd=False) as f:
            w = LineWriter(f)
            assert w.write("x\n")
            assert not w.close("final\n", timeout=0.2)  # nobody reads: not written
            assert pending(r) == filled and not w.broken
            os.close(r)  # the blocked write fails (EPIPE); nothing more is written
            r = -1
            wait_until(lambda: w.broken, "the writer saw the reader go")
    finally:
        if r >= 0:
            os.close(r)
        os.close(wfd)


def test_a_reader_that_went_away_breaks_the_writer_quietly() -> None:
    r, wfd = os.pipe()
    os.close(r)
    broke = threading.Event()
    try:
        with os.fdopen(wfd, "w", closefd=False) as f:
            w = LineWriter(f, on_broken=broke.set)
            w.write("a\n")
            assert broke.wait(30)
            assert not w.write("b\n")
            assert not w.close("final\n")
            assert w.broken and isinstance(w.error, BrokenPipeError)
            assert w.dropped == 3 and w.written == 0
    finally:
        os.close(wfd)


def test_view_lines_carry_the_count_dropped_before_them() -> None:
    out = BlockingFile()
    view = LiveView(out, json_lines=True)
    view.writer = LineWriter(out, max_pending=1)
    stats = {"receiver": {"frames": 1}, "streams": {}}
    view.update(stats)
    assert out.entered.wait(30)
    view.update(stats)  # queued
    view.update(stats)  # dropped
    view.update(stats)  # dropped
    out.release.set()
    assert view.final(stats, timeout=30)
    counts = [json.loads(t)["output_lines_dropped"] for t in out.texts]
    assert counts == [0, 0, 2]
    assert output_report(view) == [
        "2 output lines dropped: stdout was not read fast enough "
        "(frames are never dropped for output)"
    ]


def test_plain_and_table_views_say_how_many_were_dropped() -> None:
    out = BlockingFile()
    view = LiveView(out, tty=False)
    view.writer = LineWriter(out, max_pending=1)
    stats = {"receiver": {"frames": 1}, "streams": {}}
    view.update(stats)
    assert out.entered.wait(30)
    view.update(stats)
    view.update(stats)
    view.update(stats)
    out.release.set()
    wait_until(lambda: view.writer.written == 2, "the first two lines are written")
    view.update(stats)  # the next line that gets through
    assert view.final(stats, timeout=30)
    assert "output lines dropped" not in out.texts[0]
    assert out.texts[2].endswith(" | output lines dropped 2\n")
    assert "output: 2 view updates dropped" in out.texts[-1]


F_SETPIPE_SZ = getattr(fcntl, "F_SETPIPE_SZ", 1031)


def fill_pipe(wfd: int) -> int:
    """Shrink the pipe to one page and fill it to the last byte; returns the bytes written."""
    with contextlib.suppress(OSError):
        fcntl.fcntl(wfd, F_SETPIPE_SZ, 4096)
    os.set_blocking(wfd, False)
    n = 0
    try:
        for chunk in (4096, 1):
            with contextlib.suppress(BlockingIOError):
                while True:
                    n += os.write(wfd, b"#" * chunk)
    finally:
        os.set_blocking(wfd, True)
    return n


def pending(rfd: int) -> int:
    """Bytes in a pipe, not yet read."""
    buf = bytearray(4)
    fcntl.ioctl(rfd, termios.FIONREAD, buf)
    return int.from_bytes(buf, sys.byteorder)


def udp_queued(port: int) -> int:
    """Bytes waiting in the receive queue of the UDP socket bound to ``port`` (/proc/net/udp);
    0 once the socket is closed (the receiver stopped: the last burst completed --frames)."""
    with open("/proc/net/udp") as f:
        for line in f.readlines()[1:]:
            fields = line.split()
            if fields[1].endswith(f":{port:04X}"):
                return int(fields[4].split(":")[1], 16)
    return 0


def wait_until(condition, what: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting until {what}")
        time.sleep(0.001)  # polling the condition


def read_to_eof(rfd: int, timeout: float = 60.0) -> bytes:
    chunks = []
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0 or not select.select([rfd], [], [], left)[0]:
            raise AssertionError("the process never closed its stdout")
        chunk = os.read(rfd, 1 << 16)
        if not chunk:
            return b"".join(chunks)
        chunks.append(chunk)


@linux_only
def test_listen_with_a_stdout_nobody_reads_receives_every_frame() -> None:
    """The stdout pipe is full before the receiver starts, and stays full while 20,000 Calc
    datagrams arrive (sent in bursts the socket buffer holds, each once the last was read)."""
    sent = 20_000
    port = free_port()
    r, wfd = os.pipe()
    proc = None
    try:
        filled = fill_pipe(wfd)
        proc = subprocess.Popen(
            [sys.executable, "-m", "mocapstream", "listen", "--udp", f"127.0.0.1:{port}",
             "--json", "--interval", "0.05", "--frames", str(sent)],
            stdout=wfd, stderr=subprocess.PIPE, text=True, env=ENV,
        )
        os.close(wfd)
        wfd = -1
        wait_udp_bound(port, proc)
        datagrams = packets(make_frames(sent))
        with Sender(("127.0.0.1", port)) as tx:
            for i in range(0, sent, 32):
                tx.send(*datagrams[i : i + 32])
                wait_until(lambda: udp_queued(port) == 0,
                           f"the receiver read datagrams {i}-{i + 31} (stdout full)")
        assert pending(r) == filled  # the fill check: not one byte got out while receiving
        data = read_to_eof(r)
        proc.wait(timeout=30)
        err = proc.stderr.read()
    finally:
        if proc is not None:
            proc.kill()
            proc.wait()
            proc.stderr.close()
        os.close(r)
        if wfd >= 0:
            os.close(wfd)
    assert proc.returncode == 0, err
    assert data[:filled] == b"#" * filled
    lines = [json.loads(line) for line in data[filled:].decode().splitlines()]
    final = lines[-1]
    stream = final["streams"]["0"]
    assert stream["frames"] == sent and stream["gaps"] == 0
    assert final["receiver"]["udp"]["datagrams"] == sent
    assert final["receiver"]["malformed_total"] == 0
    assert final["output_lines_dropped"] > 0
    counts = [line["output_lines_dropped"] for line in lines]
    assert counts == sorted(counts)
    assert f"{final['output_lines_dropped']} output lines dropped: stdout" in err
    assert "Traceback" not in err


def test_listen_stops_quietly_when_its_reader_goes_away() -> None:
    """``listen --json | head -1``: the view is listen's product, so a reader gone ends it
    (status 0, nothing on stderr), as a pipeline expects."""
    port = free_port()
    r, wfd = os.pipe()
    os.close(r)
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "mocapstream", "listen", "--udp", f"127.0.0.1:{port}",
             "--json", "--interval", "0.05"],
            stdout=wfd, stderr=subprocess.PIPE, text=True, env=ENV,
        )
    finally:
        os.close(wfd)
    try:
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0 and err == ""


def test_log_records_never_wait_for_a_stuck_stderr() -> None:
    import logging

    from mocapstream.live.line_writer import LineLogHandler

    out = BlockingFile()
    handler = LineLogHandler(LineWriter(out, max_pending=3))
    log = logging.getLogger("mocapstream.test-line-log")
    log.addHandler(handler)
    log.propagate = False
    try:
        log.warning("first")
        assert out.entered.wait(30)  # the writer thread is stuck in write("first")
        for i in range(10):
            log.warning("kind %d", i)  # returns at once: 3 queued, 7 dropped
        assert handler.writer.dropped == 7
        out.release.set()
        assert handler.writer.close(timeout=30)
        assert out.texts == ["first\n", "kind 0\n", "kind 1\n", "kind 2\n"]
    finally:
        log.removeHandler(handler)


def test_the_command_line_logs_through_the_writer_thread() -> None:
    import logging

    from mocapstream.cli import _log_off_the_loop
    from mocapstream.live.line_writer import LineLogHandler

    handler = _log_off_the_loop()
    logger = logging.getLogger("mocapstream")
    try:
        assert isinstance(handler, LineLogHandler)
        assert handler in logger.handlers
        assert handler.level == logging.WARNING
        assert logger.propagate is False  # printed once, not again by a host's root handler
    finally:
        logger.removeHandler(handler)
        logger.propagate = True
        handler.writer.close(timeout=5)


def test_a_library_view_writes_at_once_and_leaves_no_thread() -> None:
    import io

    before = threading.active_count()
    out = io.StringIO()
    view = LiveView(out, json_lines=True)  # a script's view: no final() needed
    view.update({"receiver": {"frames": 3}, "streams": {}})
    assert json.loads(out.getvalue())["receiver"]["frames"] == 3
    assert threading.active_count() == before

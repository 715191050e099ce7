"""``mocapstream listen`` as a user runs it: a real process, real UDP, real signals."""

from __future__ import annotations

import io
import json
import signal
import socket
import subprocess
import sys

import pytest

from mocapstream.cli._common import AddressError, parse_host_port
from mocapstream.live.view import LiveView, format_plain, format_view

from .cli_helpers import ENV, free_port, start, wait_udp_bound
from .receiver_helpers import make_frames, packets


def listen(*args: str) -> subprocess.Popen:
    return start("listen", *args)


def test_parse_host_port() -> None:
    assert parse_host_port("127.0.0.1:7012") == ("127.0.0.1", 7012)
    assert parse_host_port(":7001") == ("0.0.0.0", 7001)
    assert parse_host_port("7012") == ("0.0.0.0", 7012)
    assert parse_host_port("[::1]:9") == ("::1", 9)
    assert parse_host_port("localhost:0", default_host="x") == ("localhost", 0)
    for bad in ("nohost", "1.2.3.4:99999", "::1:7", "[::1]7", "h:p", "a" * 70 + ".example:7001"):
        with pytest.raises(AddressError):
            parse_host_port(bad)


def test_frames_then_json_stats_and_exit_zero() -> None:
    port = free_port()
    proc = listen("--udp", f"127.0.0.1:{port}", "--json", "--frames", "30", "--interval", "0.2")
    try:
        wait_udp_bound(port, proc)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.sendto(b"\x00" * 10, ("127.0.0.1", port))  # first: read before the 30th frame
        frames = make_frames(31)
        frames["frame"][10:] += 2  # frames 10 and 11 never sent: a gap of 2
        for p in packets(frames):
            tx.sendto(p, ("127.0.0.1", port))
        tx.close()
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    last = json.loads(out.strip().splitlines()[-1])
    stream = last["streams"]["0"]
    assert stream["frames"] >= 30 and stream["gaps"] == 2
    assert last["receiver"]["malformed"] == {"too-short": 1}
    assert last["receiver"]["udp"]["address"] == ["127.0.0.1", port]


def test_ctrl_c_ends_cleanly_with_a_summary() -> None:
    port = free_port()
    proc = listen("--udp", f"127.0.0.1:{port}")
    try:
        wait_udp_bound(port, proc)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for p in packets(make_frames(5)):
            tx.sendto(p, ("127.0.0.1", port))
        tx.close()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    # the view is human text: on stderr; stdout stays for machine output (--json)
    assert "avatar" in err and "rate Hz" in err and "Traceback" not in err and out == ""


@pytest.mark.parametrize(
    "args, message, status",
    [
        (["--udp", "no-port"], "bad --udp address 'no-port'", 2),
        (["--udp", "127.0.0.1:70000"], "port must be a number", 2),
        (["--udp", "10.255.255.1:7012"], "cannot listen on UDP 10.255.255.1:7012", 1),
        (["--tcp", "[::1"], "bad --tcp address", 2),
    ],
)
def test_bad_address_is_one_clear_line_and_the_documented_status(
    args: list[str], message: str, status: int
) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "mocapstream", "listen", *args],
        capture_output=True, text=True, env=ENV, timeout=30,
    )
    assert proc.returncode == status
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr


STATS = {
    "receiver": {
        "format": "calc", "uptime_s": 3.0, "frames": 480, "malformed": {"too-short": 2},
        "malformed_total": 2,
        "udp": {"address": ["0.0.0.0", 7012], "rcvbuf_granted": 8 << 20, "datagrams": 482},
    },
    "streams": {
        "0": {"avatar": 0, "name": "Alice", "frames": 480, "rate_hz": 240.0, "numbered": True,
              "gaps": 3, "duplicates": 0, "reordered": 1, "restarts": 0, "lost_pct": 1.25,
              "latency": {"p50_us": 120.0, "p99_us": 580.0}, "overrun_frames": 0,
              "block_lost": 0, "skipped": 0},
    },
}


def test_view_formats_the_numbers() -> None:
    lines = format_view(STATS)
    assert "udp 0.0.0.0:7012" in lines[0] and "8.0 MiB" in lines[0]
    row = lines[2].split()
    assert row[:4] == ["0", "Alice", "240.0", "480"] and row[4] == "3"
    assert row[-4:] == ["1.25", "0.12", "0.58", "0"]
    assert lines[-1] == "malformed: too-short 2"
    assert "filtered" not in lines[0]
    udp = {**STATS["receiver"]["udp"], "filtered": 17}  # from senders --allow-from leaves out
    filtered = format_view({**STATS, "receiver": {**STATS["receiver"], "udp": udp}})
    assert "datagrams 482  filtered 17" in filtered[0]
    plain = format_plain(STATS)
    assert "avatar 0: 240.0 Hz gaps 3 lost 1.25% p50 0.12 ms p99 0.58 ms" in plain


def test_live_view_refreshes_in_place_on_a_tty_only() -> None:
    tty = io.StringIO()
    view = LiveView(tty, tty=True, background=False)
    view.update(STATS)
    view.update(STATS)
    assert tty.getvalue().count("\x1b[4F") == 1  # moved up over the 4 lines drawn before
    pipe = io.StringIO()
    LiveView(pipe, tty=False, background=False).update(STATS)
    assert "\x1b" not in pipe.getvalue() and pipe.getvalue().count("\n") == 1

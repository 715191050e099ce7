"""``mocapstream replay`` as a user runs it: a real process, real sockets, exit statuses."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np

from mocapstream.capture.csv import write_csv
from mocapstream.codecs import calc
from mocapstream.synth import generate


def _run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mocapstream", "replay", *args],
                          capture_output=True, text=True, timeout=timeout)


def _sink() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def _drain(s: socket.socket) -> list[bytes]:
    """Everything the (finished) sender left in the socket buffer."""
    out = []
    while True:
        try:
            out.append(s.recv(65536))
        except BlockingIOError:
            return out


def test_csv_replay_json_summary_and_packets(tmp_path: Path):
    frames = generate(90, 60.0, seed=2)
    path = tmp_path / "take.csv.gz"
    write_csv(path, frames)
    rx = _sink()
    host, port = rx.getsockname()
    r = _run(str(path), "--udp", f"{host}:{port}", "--fps", "600", "--drop", "0.1",
             "--seed", "3", "--json", "--quiet")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    got = [calc.decode(p)[0] for p in _drain(rx)]
    assert s["frames"] == 90 and s["rate_hz"] == 600
    assert len(got) == s["packets_sent"] == s["frames_sent"] == 90 - s["faults"]["dropped"]
    assert s["faults"]["dropped"] > 0 and s["seed"] == 3
    byframe = {int(g["frame"]): g for g in got}
    for f, g in byframe.items():
        np.testing.assert_array_equal(g["bone_quat"], frames["bone_quat"][f])
    assert r.stderr == ""


def test_no_capture_replays_the_bundled_fixture():
    rx = _sink()
    host, port = rx.getsockname()
    r = _run("--udp", f"{host}:{port}", "--max", "--frames", "5")
    assert r.returncode == 0, r.stderr
    assert "bundled walk-60hz.csv.gz" in r.stderr
    assert "frames 5 played" in r.stderr and r.stdout == ""
    assert len(_drain(rx)) == 5


def test_a_capture_that_does_not_parse_fails_before_sending(tmp_path: Path):
    path = tmp_path / "bad.csv"
    path.write_text("Frame-No,Hips-Sensor-Lost,Nonsense-Column\n0,0,1\n")
    rx = _sink()
    host, port = rx.getsockname()
    r = _run(str(path), "--udp", f"{host}:{port}")
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0], r.stderr
    assert _drain(rx) == []


def test_a_bad_line_later_stops_with_the_message(tmp_path: Path):
    frames = generate(200, 60.0)
    path = tmp_path / "late.csv"
    write_csv(path, frames)
    text = path.read_text().splitlines()
    text[150] = text[150].replace(",", ",oops,", 1)
    path.write_text("\n".join(text) + "\n")
    rx = _sink()
    host, port = rx.getsockname()
    r = _run(str(path), "--udp", f"{host}:{port}", "--fps", "2000", "--json", "--quiet")
    assert r.returncode == 1
    s = json.loads(r.stdout)
    assert s["ended"] == "error" and "line 151" in s["error"]
    assert "line 151" in r.stderr
    sent = _drain(rx)
    # every batch the reader delivered before the bad line went out (batches of BATCH_FRAMES)
    from mocapstream.replay.sources import BATCH_FRAMES

    assert 149 - BATCH_FRAMES < len(sent) == s["frames"] <= 149


def test_port_in_use_and_unknown_host_are_one_line_each():
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen()
    port = blocker.getsockname()[1]
    r = _run("--tcp-listen", f"127.0.0.1:{port}", "--quiet")
    blocker.close()
    assert r.returncode == 1
    assert r.stderr.strip().splitlines() == [
        f"mocapstream replay: cannot listen on TCP 127.0.0.1:{port}: Address already in use"
    ]
    r = _run("--udp", "no-such-host.invalid:7012", "--quiet")
    assert r.returncode == 1
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith("mocapstream replay: cannot resolve host 'no-such-host.invalid'")


def test_bad_options_exit_2():
    r = _run("--drop", "1.5")
    assert r.returncode == 2 and "probability" in r.stderr
    r = _run("--drop", "0.7", "--corrupt", "0.7", "--quiet")
    assert r.returncode == 2 and "must not exceed 1" in r.stderr

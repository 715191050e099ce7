"""The command line's contract (docs/CLI.md): every command, given bad arguments or a world that
refuses (a busy port, a missing file, a file of the wrong kind), writes no traceback, exactly one
line on stderr (``mocapstream <command>: ...``), and exits with the documented status."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from mocapstream.cli import COMMANDS, main
from mocapstream.cli.contract import EXIT_FAILURE, EXIT_STATUSES, EXIT_USAGE, zmq_url

from .cli_helpers import ENV

FIXTURE = str(Path(__file__).resolve().parents[1] / "fixtures" / "walk-60hz.csv.gz")


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """Ports held by someone else, files that are missing, of the wrong kind, already there."""
    tmp = tmp_path_factory.mktemp("contract")
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    tcp = socket.socket()
    tcp.bind(("127.0.0.1", 0))
    tcp.listen()
    garbage = tmp / "garbage.csv"
    garbage.write_text("this,is,not\na,capture,file\n")
    exists = tmp / "exists.csv"
    exists.write_text("keep me\n")
    notes = tmp / "notes.md"  # not a capture by its name or its content
    notes.write_text("# my notes\n")
    yield {
        "UDP": f"127.0.0.1:{udp.getsockname()[1]}",
        "TCP": f"127.0.0.1:{tcp.getsockname()[1]}",
        "ZMQ": f"tcp://127.0.0.1:{tcp.getsockname()[1]}",
        "MISSING": str(tmp / "missing.csv"),
        "GARBAGE": str(garbage),
        "DIR": str(tmp),
        "EXISTS": str(exists),
        "NEW": str(tmp / "new.csv"),
        "NODIR": str(tmp / "no-such-dir" / "out.csv"),
        "FIXTURE": FIXTURE,
        "NOTES": str(notes),
        "EMPTY": "",  # an empty argument
    }
    udp.close()
    tcp.close()


U, F = EXIT_USAGE, EXIT_FAILURE
# (command line, status): every command, each class of mistake it can meet
CASES: list[tuple[str, int]] = [
    ("demo --seconds -1", U),
    ("demo --interval 0", U),
    ("demo --format nope", U),
    ("demo --capture MISSING", F),
    ("demo --capture GARBAGE", F),
    ("info", U),
    ("info MISSING", F),
    ("info DIR", F),
    ("info GARBAGE", F),
    ("info NOTES", U),
    ("info FIXTURE --rate 0", U),
    ("listen --udp no-port", U),
    ("listen --udp 127.0.0.1:70000", U),
    ("listen --duration -1", U),
    ("listen --frames 0", U),
    ("listen --interval 0", U),
    ("listen --udp UDP", F),
    ("listen --udp 10.255.255.1:7012", F),
    ("listen --format nope", U),
    ("listen --format bvh-legacy --rotation-order QQQ", U),
    ("listen --tcp 127.0.0.1:0", U),
    ("replay --udp 127.0.0.1:0", U),
    ("replay --udp nohost", U),
    ("replay MISSING --udp 127.0.0.1:9", F),
    ("replay DIR --udp 127.0.0.1:9", F),
    ("replay GARBAGE --udp 127.0.0.1:9", F),
    ("replay NOTES --udp 127.0.0.1:9", U),
    ("replay --format nope", U),
    ("replay --drop 1.5", U),
    ("replay --format bvh --rotation-order QQQ --udp 127.0.0.1:9", U),
    ("replay --wait-clients 2 --udp 127.0.0.1:9 --max", U),
    ("replay --restart-every 1 --udp 127.0.0.1:9", U),
    ("replay --frames 0", U),
    ("replay --start 1000000 --max --quiet --udp 127.0.0.1:9", U),
    ("replay --tcp-listen TCP", F),
    ("replay --record-dir DIR --udp 127.0.0.1:9", U),
    ("replay --tcp-listen 127.0.0.1:0 --record-dir MISSING", U),
    ("replay --tcp-listen 127.0.0.1:0 --record-dir EMPTY", U),  # not "this directory"
    ("replay --udp no-such-host.invalid:7012", F),
    ("publish --bind foo", U),
    ("publish --bind tcp://10.1.2.3:7020", U),
    ("publish --frames 0", U),
    ("publish --udp UDP", F),
    ("publish --udp 127.0.0.1:0 --bind ZMQ", F),
    ("publish --udp 127.0.0.1:0 --bind tcp://10.255.255.1:7020 --bind-any", F),
    ("subscribe notaurl", U),
    ("subscribe tcp://127.0.0.1:0", U),
    ("subscribe tcp://*:7020", U),
    ("subscribe --duration 0", U),
    ("subscribe --max-message-bytes 5", U),
    ("subscribe --curve-secret MISSING", U),
    ("subscribe tcp://127.0.0.1:9 --curve-secret MISSING --curve-server-key MISSING", F),
    ("subscribe tcp://127.0.0.1:9 --curve-secret GARBAGE --curve-server-key GARBAGE", F),
    ("publish --curve-secret MISSING", U),
    ("publish --curve-allow DIR", U),
    ("publish --udp 127.0.0.1:0 --curve-secret MISSING --curve-allow DIR", F),
    ("publish --udp 127.0.0.1:0 --curve-secret GARBAGE --curve-allow DIR", F),
    ("publish --allow lab-pc", U),
    ("publish --allow 127.0.0.1 --bind tcp://10.1.2.3:7020", U),
    ("keys", U),
    ("keys generate", U),
    ("keys generate DIR --name a/b", U),
    ("keys generate EXISTS", U),  # a file where the directory goes: "not a directory"
    ("keys generate /sys/mocapstream-keys", F),
    ("record --split-size 0", U),
    ("record --zmq garbage --out NEW", U),
    ("record --out DIR/x.txt", U),
    ("record --out EXISTS --udp 127.0.0.1:0", U),
    ("record --out NEW --frames 0", U),
    ("record --out NEW --compression zstd", U),
    ("record --out NEW --flush-interval nan", U),
    ("record --out NEW --tcp 127.0.0.1:0", U),
    ("record --out NEW --udp UDP", F),
    ("record --out NEW --zmq tcp://127.0.0.1:9 --curve-secret MISSING", U),
    ("record --out NEW --udp 127.0.0.1:0 --curve-secret MISSING --curve-server-key MISSING", U),
    ("record --out NEW --zmq tcp://127.0.0.1:9 --curve-secret MISSING --curve-server-key NEW", F),
    ("record --out NODIR --udp 127.0.0.1:0", F),
    ("record --out /sys/x.csv --udp 127.0.0.1:0", F),
    ("record --out DIR/x.parquet --udp 127.0.0.1:0", U),
    ("convert", U),
    ("convert MISSING NEW", F),
    ("convert DIR NEW", F),
    ("convert GARBAGE DIR/out.mcap", F),
    ("convert FIXTURE DIR/out.txt", U),
    ("convert FIXTURE FIXTURE", U),
    ("convert FIXTURE EXISTS", U),
    ("convert FIXTURE /sys/out.csv", F),
    ("convert FIXTURE NEW --rate -5", U),
    ("convert FIXTURE DIR/out.parquet --compression zstd", U),
    ("foxglove --host 10.1.2.3", U),
    ("foxglove --port 70000", U),
    ("foxglove --zmq garbage", U),
    ("foxglove --udp UDP --port 0", F),
    ("plot", U),
    ("plot FIXTURE", U),
    ("plot FIXTURE --out DIR/p.txt", U),
    ("plot FIXTURE --out DIR/p.png --panels nope", U),
    ("plot FIXTURE --out DIR/p.png --joints Nope", U),
    ("plot FIXTURE --out DIR/p.png --at 1000", U),
    ("plot FIXTURE --out DIR/p.png --avatar 5", U),
    ("plot FIXTURE --out DIR/p.png --rate 0", U),
    ("plot MISSING --out DIR/p.png", F),
    ("plot DIR --out DIR/p.png", F),
    ("plot GARBAGE --out DIR/p.png", F),
    ("plot NOTES --out DIR/p.png", U),
    ("plot FIXTURE --out DIR/no-such-dir/p.png", F),
    ("lsl --udp UDP", F),
    ("lsl --udp 127.0.0.1:0 --fields speed", U),
    ("lsl --udp 127.0.0.1:0 --segments Hips,Tail", U),
    ("lsl --rate 0", U),
    ("lsl --frames 0", U),
    ("lsl --zmq garbage", U),
    ("record --lsl x --udp 127.0.0.1:0 --out NEW", U),
    ("listen --lsl x --tcp 127.0.0.1:7001", U),
    ("control start-capture", U),
    ("control --tcp 127.0.0.1:0 start-capture", U),
    ("control --tcp 127.0.0.1:7001", U),
    ("control --tcp 127.0.0.1:7001 start-recording", U),
    ("control --tcp 127.0.0.1:7001 stop-capture --extra Nap", U),
    ("control --tcp 127.0.0.1:7001 --timeout 0 stop-recording", U),
    ("control --tcp TCP --timeout 0.5 stop-recording", F),
    ("synth", U),
    ("synth --out DIR/take.bvh --seconds 0", U),
    ("record --udp 127.0.0.1:0 --out DIR/take.bvh", U),
    ("synth --out DIR/take.txt", U),
    ("synth --out EXISTS", U),
    ("synth --out DIR/t.mcap --seconds 0", U),
    ("synth --out DIR/t.mcap --seconds 4000", U),
    ("synth --out DIR/t.mcap --rate -1", U),
    ("synth --out DIR/t.mcap --performers 0", U),
    ("synth --out DIR/t.mcap --lost-bursts -1", U),
    ("synth --out DIR/t.mcap --seconds 0.01 --lost-bursts 1", U),
    ("synth --out NODIR", F),
]


def test_every_command_is_in_the_table() -> None:
    assert {line.split()[0] for line, _ in CASES} == set(COMMANDS)
    assert set(EXIT_STATUSES) == {0, 1, 2, 130}


@pytest.mark.parametrize("line, status", CASES, ids=[c for c, _ in CASES])
def test_bad_arguments_are_one_line_and_the_documented_status(
    line: str, status: int, world: dict[str, str], capfd: pytest.CaptureFixture[str]
) -> None:
    argv = []
    for word in line.split():
        for key in sorted(world, key=len, reverse=True):  # NODIR before DIR
            word = word.replace(key, world[key])
        argv.append(word)
    got = main(argv)
    out, err = capfd.readouterr()
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"mocapstream {argv[0]}: "), err
    assert got == status, err
    assert out == ""


def test_zmq_urls_are_checked_as_urls() -> None:
    import argparse

    assert zmq_url(bind=True)("tcp://*:*") == "tcp://*:*"
    assert zmq_url(bind=False)("tcp://[::1]:7020") == "tcp://[::1]:7020"
    assert zmq_url(bind=False)("ipc:///tmp/x") == "ipc:///tmp/x"
    for bad in ("foo", "tcp://127.0.0.1", "udp://127.0.0.1:7020", "tcp://:7020", "ipc://"):
        with pytest.raises(argparse.ArgumentTypeError):
            zmq_url(bind=True)(bad)


@pytest.mark.parametrize("command", ["subscribe", "listen"])
def test_ctrl_c_in_a_live_command_is_a_normal_end(command: str) -> None:
    args = {"subscribe": ["tcp://127.0.0.1:9"], "listen": ["--udp", "127.0.0.1:0"]}[command]
    proc = subprocess.Popen(
        [sys.executable, "-m", "mocapstream", command, *args, "--interval", "0.2"]
        if command == "listen" else [sys.executable, "-m", "mocapstream", command, *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
    )
    assert proc.stderr is not None
    proc.stderr.readline()  # the view is on stderr: it runs, and its signal handlers are in
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "Traceback" not in err


# --- the --json schema: every command's lines, validated against cli/report.py --------------


def _json_lines(text: str) -> list[dict]:
    import json

    lines = [json.loads(line) for line in text.splitlines() if line.strip()]
    assert lines, "no JSON line on stdout"
    return lines


def _valid(lines: list[dict], command: str, last: str = "summary") -> None:
    from mocapstream.cli.report import validate

    for obj in lines:
        assert validate(obj) == [], (obj, validate(obj))
        assert obj["command"] == command
    assert lines[-1]["type"] == last
    assert all(obj["type"] == "progress" for obj in lines[:-1])


def _send_until(proc: subprocess.Popen, port: int, n: int = 10, timeout: float = 30.0) -> None:
    """Send numbered frames to ``port`` until ``proc`` exits (it stops at --frames)."""
    import time

    from .receiver_helpers import make_frames, packets

    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    deadline, start = time.monotonic() + timeout, 0
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            for p in packets(make_frames(n, start=start)):
                tx.sendto(p, ("127.0.0.1", port))
            start += n
            try:
                proc.wait(timeout=0.05)  # the condition: the process is done
            except subprocess.TimeoutExpired:
                pass
    finally:
        tx.close()


def _cli(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "mocapstream", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV)


def test_json_of_listen_record_publish_and_subscribe_follows_the_schema(tmp_path: Path) -> None:
    from .cli_helpers import free_port, wait_udp_bound

    port = free_port()
    proc = _cli("listen", "--udp", f"127.0.0.1:{port}", "--json", "--frames", "30",
                "--interval", "0.05")
    wait_udp_bound(port, proc)
    _send_until(proc, port)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    lines = _json_lines(out)
    _valid(lines, "listen")
    assert lines[-1]["frames"] >= 30 and lines[-1]["per_avatar"]["0"]["frames"] >= 30

    port = free_port()
    take = tmp_path / "take.mcap"
    proc = _cli("record", "--udp", f"127.0.0.1:{port}", "--out", str(take), "--frames", "40",
                "--json")
    wait_udp_bound(port, proc)
    _send_until(proc, port)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    (summary,) = _json_lines(out)
    _valid([summary], "record")
    assert summary["frames"] == 40 and summary["per_avatar"]["0"]["frames"] == 40

    # info on what record wrote: MCAP metadata as numbers and objects, wall times readable
    info = _run_json("info", str(take))
    _valid(info, "info", last="info")
    assert {a: v["frames"] for a, v in info[0]["per_avatar"].items()} == {"0": 40}
    assert isinstance(info[0]["per_avatar"]["0"]["rate_hz"], float)  # from its receive times
    assert isinstance(info[0]["session"]["created_at"], str)
    assert isinstance(info[0]["summary"]["frames"], int)

    udp, zport = free_port(), free_port(socket.SOCK_STREAM)
    pub = _cli("publish", "--udp", f"127.0.0.1:{udp}", "--bind", f"tcp://127.0.0.1:{zport}",
               "--json", "--duration", "60")
    wait_udp_bound(udp, pub)
    sub = _cli("subscribe", f"tcp://127.0.0.1:{zport}", "--json", "--frames", "20")
    try:
        _send_until(sub, udp)
        out, err = sub.communicate(timeout=30)
        assert sub.returncode == 0, err
        lines = _json_lines(out)
        _valid(lines, "subscribe")
        assert lines[-1]["frames"] >= 20
    finally:
        pub.send_signal(signal.SIGINT)
        pout, perr = pub.communicate(timeout=30)
    assert pub.returncode == 0, perr
    lines = _json_lines(pout)
    _valid(lines, "publish")
    assert lines[-1]["frames"] >= 20


def _run_json(*args: str) -> list[dict]:
    r = subprocess.run([sys.executable, "-m", "mocapstream", *args, "--json"],
                       capture_output=True, text=True, env=ENV, timeout=120)
    assert r.returncode == 0, r.stderr
    return _json_lines(r.stdout)


def test_json_of_info_replay_demo_and_convert_follows_the_schema(tmp_path: Path) -> None:
    info = _run_json("info", FIXTURE)
    _valid(info, "info", last="info")
    assert isinstance(info[0]["lost_pct"], float) and "Hips" in info[0]["lost_pct_by_segment"]
    replay = _run_json("replay", FIXTURE, "--udp", "127.0.0.1:9", "--max", "--frames", "20")
    _valid(replay, "replay")
    assert replay[0]["frames"] == 20
    demo = _run_json("demo", "--seconds", "0.5")
    _valid(demo, "demo")
    assert demo[0]["frames"] == demo[0]["frames_sent"] == 30
    assert set(demo[0]["latency_ms"]) == {"p50", "p99"}
    convert = _run_json("convert", FIXTURE, str(tmp_path / "walk.mcap"))
    _valid(convert, "convert")
    assert convert[0]["per_avatar"]["0"]["frames"] == convert[0]["frames"] == 360


def test_the_same_quantity_has_the_same_key_in_every_command() -> None:
    from mocapstream.cli.report import SHARED, validate

    assert "lost_pct" in SHARED and "lost_percent" not in SHARED
    bad = {"schema": "mocapstream.cli/1", "command": "info", "type": "info", "frames": "300",
           "per_avatar": {"0": 300}, "summary": {"per_avatar": "{}"},
           "created_wall_ns": 1797468650158669720}
    problems = validate(bad)
    assert any("frames is str" in p for p in problems)
    assert any("per_avatar['0']" in p for p in problems)
    assert any("JSON inside a string" in p for p in problems)
    assert any("raw nanoseconds" in p for p in problems)


# --- nothing succeeds silently ---------------------------------------------------------------


def _stderr_until(proc: subprocess.Popen, needle: str, timeout: float = 30.0) -> str:
    """Read the child's stderr line by line until one holds ``needle`` (or it exits)."""
    import threading

    found: list[str] = []
    done = threading.Event()

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            if needle in line:
                found.append(line)
                done.set()
                return
        done.set()

    threading.Thread(target=read, daemon=True).start()
    done.wait(timeout)
    return found[0] if found else ""


@pytest.mark.parametrize("command", ["listen", "subscribe", "record"])
def test_a_source_with_nothing_behind_it_is_said(command: str, tmp_path: Path) -> None:
    from .cli_helpers import free_port

    port = free_port(socket.SOCK_STREAM if command == "subscribe" else socket.SOCK_DGRAM)
    args = {
        "listen": ["--udp", f"127.0.0.1:{port}"],
        "subscribe": [f"tcp://127.0.0.1:{port}"],
        "record": ["--udp", f"127.0.0.1:{port}", "--out", str(tmp_path / "x.csv")],
    }[command]
    proc = _cli(command, *args, "--duration", "60")
    try:
        line = _stderr_until(proc, "nothing has arrived")
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
    assert f"127.0.0.1:{port}" in line, line
    assert ("publisher" if command == "subscribe" else "sender") in line
    assert proc.returncode == 0


def test_packets_of_another_format_name_the_format_to_pass() -> None:
    from .cli_helpers import free_port, wait_udp_bound

    port = free_port()
    proc = _cli("listen", "--udp", f"127.0.0.1:{port}", "--duration", "60", "--interval", "0.2")
    try:
        wait_udp_bound(port, proc)
        r = subprocess.run([sys.executable, "-m", "mocapstream", "replay", FIXTURE, "--format",
                            "bvh", "--udp", f"127.0.0.1:{port}", "--max", "--frames", "20",
                            "--quiet"], capture_output=True, text=True, env=ENV, timeout=60)
        assert r.returncode == 0, r.stderr
        line = _stderr_until(proc, "pass --format")
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
    assert "start like bvh; pass --format bvh (or bvh-legacy)" in line, line


def test_the_contract_is_documented_in_one_place() -> None:
    from mocapstream.cli.report import PER_AVATAR, SHARED

    root = Path(__file__).resolve().parents[1]
    doc = (root / "docs" / "CLI.md").read_text()
    readme = (root / "README.md").read_text()
    for status in EXIT_STATUSES:
        assert f"\n| {status} |" in doc and f"\n| {status} |" in readme, status
    assert "docs/CLI.md" in readme
    for key in (*SHARED, *PER_AVATAR):
        assert f"| `{key}` |" in doc, key


def test_messages_name_options_not_keywords(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    from mocapstream.capture.csv import write_csv
    from mocapstream.cli.contract import cli_words

    from .receiver_helpers import make_frames

    assert cli_words("(set one with fps=)", {"fps": "--fps"}) == "(set one with --fps)"
    assert cli_words("restart_every must be at least 2; frames", ["restart_every", "frames"]) == (
        "--restart-every must be at least 2; frames")
    assert main(["publish", "--bind", "tcp://10.1.2.3:7020"]) == EXIT_USAGE
    err = capfd.readouterr().err
    assert "--bind-any" in err and "allow_remote" not in err
    # a capture that does not say its rate: the note names --fps, not fps=
    path = tmp_path / "take.csv"  # no rate in the name
    write_csv(path, make_frames(3))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        assert main(["replay", str(path), "--udp", f"127.0.0.1:{rx.getsockname()[1]}",
                     "--max"]) == 0
    err = capfd.readouterr().err
    assert "--fps" in err and "fps=" not in err, err


@pytest.mark.parametrize(("source", "words"), [
    ("lsl:mocapstream 0", "LSL outlet"),
    ("tcp://127.0.0.1:7020", "publisher bound there"),
])
def test_a_silent_source_is_named_by_its_kind(source: str, words: str) -> None:
    """An LSL inlet that gets nothing is not told to start a ZeroMQ publisher."""
    from mocapstream.cli.notices import Notices

    n = Notices("record", source, wire_format="calc", after_s=3.0)
    n.check({"receiver": {"frames": 0}}, now=n.started + 3.5)
    assert words in n.said["nothing"] and source in n.said["nothing"]

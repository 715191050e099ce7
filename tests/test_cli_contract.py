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
    ("info FIXTURE --rate 0", U),
    ("listen --udp no-port", U),
    ("listen --udp 127.0.0.1:70000", U),
    ("listen --duration -1", U),
    ("listen --frames 0", U),
    ("listen --interval 0", U),
    ("listen --udp UDP", F),
    ("listen --udp 10.255.255.1:7012", F),
    ("listen --format nope", U),
    ("replay --udp 127.0.0.1:0", U),
    ("replay --udp nohost", U),
    ("replay MISSING --udp 127.0.0.1:9", F),
    ("replay DIR --udp 127.0.0.1:9", F),
    ("replay GARBAGE --udp 127.0.0.1:9", F),
    ("replay --format nope", U),
    ("replay --drop 1.5", U),
    ("replay --restart-every 1 --udp 127.0.0.1:9", U),
    ("replay --frames 0", U),
    ("replay --start 1000000 --max --quiet --udp 127.0.0.1:9", U),
    ("replay --tcp-listen TCP", F),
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
    ("record", U),
    ("record --zmq garbage --out NEW", U),
    ("record --out DIR/x.txt", U),
    ("record --out EXISTS --udp 127.0.0.1:0", U),
    ("record --out NEW --frames 0", U),
    ("record --out NEW --compression zstd", U),
    ("record --out NEW --udp UDP", F),
    ("record --out NODIR --udp 127.0.0.1:0", F),
    ("record --out /sys/x.csv --udp 127.0.0.1:0", F),
    ("convert", U),
    ("convert MISSING NEW", F),
    ("convert DIR NEW", F),
    ("convert GARBAGE DIR/out.mcap", F),
    ("convert FIXTURE DIR/out.txt", U),
    ("convert FIXTURE FIXTURE", U),
    ("convert FIXTURE EXISTS", U),
    ("convert FIXTURE /sys/out.csv", F),
    ("convert FIXTURE NEW --rate -5", U),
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

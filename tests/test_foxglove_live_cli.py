"""``mocapstream foxglove`` at its edges: without the ``foxglove`` extra, on a busy port, asked
to serve other machines without ``--bind-any``."""

from __future__ import annotations

import socket
import subprocess
import sys

import pytest

from .cli_helpers import ENV, free_port

#: Runs the CLI with the SDK's import blocked, as on an install without the extra.
BLOCKED = (
    "import sys; sys.modules['foxglove'] = None\n"
    "from mocapstream.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


def run_blocked(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCKED, *args], capture_output=True,
                          text=True, env=ENV, timeout=60)


def test_without_the_extra_it_says_how_to_install_it_in_one_line() -> None:
    udp = free_port()
    done = run_blocked("foxglove", "--udp", f"127.0.0.1:{udp}", "--port", "0")
    assert done.returncode == 1
    assert done.stderr.splitlines() == [
        "mocapstream foxglove: mocapstream foxglove needs foxglove: "
        "python3 -m pip install 'mocapstream[foxglove]'"
    ]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", udp))  # it never opened its receiver


def test_without_the_extra_help_and_the_other_commands_work() -> None:
    helped = run_blocked("--help")
    assert helped.returncode == 0 and "foxglove" in helped.stdout
    own = run_blocked("foxglove", "--help")
    assert own.returncode == 0 and "--bind-any" in own.stdout
    listened = run_blocked("listen", "--udp", f"127.0.0.1:{free_port()}", "--duration", "0.2")
    assert listened.returncode == 0, listened.stderr


def test_a_busy_port_is_one_line_and_status_1() -> None:
    pytest.importorskip("foxglove")
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        done = subprocess.run(
            [sys.executable, "-m", "mocapstream", "foxglove", "--udp",
             f"127.0.0.1:{free_port()}", "--port", str(port)],
            capture_output=True, text=True, env=ENV, timeout=60)
    assert done.returncode == 1
    (line,) = done.stderr.splitlines()
    assert line.startswith(f"mocapstream foxglove: cannot serve on 127.0.0.1:{port}: ")
    assert "in use" in line


def test_other_interfaces_only_with_bind_any() -> None:
    done = subprocess.run([sys.executable, "-m", "mocapstream", "foxglove", "--host", "0.0.0.0"],
                          capture_output=True, text=True, env=ENV, timeout=60)
    assert done.returncode == 2
    (line,) = done.stderr.splitlines()
    assert "--host 0.0.0.0 is not a loopback address" in line and "--bind-any" in line

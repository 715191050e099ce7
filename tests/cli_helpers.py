"""Running ``mocapstream`` commands as subprocesses in tests: start one, find a free port, wait
until it holds its UDP port (polling a condition with a deadline, never a guessed sleep)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(command: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "mocapstream", command, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )


def wait_udp_bound(port: int, proc: subprocess.Popen, timeout: float = 30.0) -> None:
    """The child holds the port once binding it here fails."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"process exited early: {proc.communicate()}")
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return
        finally:
            probe.close()
        time.sleep(0.02)  # polling the child's bind
    raise AssertionError("the process never bound its UDP port")

"""Addresses and the UDP target: what the replay's sending thread writes datagrams to."""

from __future__ import annotations

import contextlib
import socket
from typing import Any

from .errors import ReplayError


def resolve(host: str, port: int, kind: int, *, passive: bool = False) -> tuple:
    """``getaddrinfo``'s first answer, or ``ReplayError`` with the host in the message."""
    try:
        infos = socket.getaddrinfo(host or None, port, type=kind,
                                   flags=socket.AI_PASSIVE if passive else 0)
    except socket.gaierror as exc:
        raise ReplayError(f"cannot resolve host {host!r}: {exc.strerror}") from None
    except (OverflowError, TypeError) as exc:
        raise ReplayError(f"bad address {host!r} port {port!r}: {exc}") from None
    return infos[0]


class UdpTarget:
    """A datagram socket aimed at one (host, port); broadcast allowed on IPv4, 1 MiB send
    buffer so a tick of several performers never meets a full one."""

    def __init__(self, host: str, port: int) -> None:
        family, kind, proto, _, addr = resolve(host, port, socket.SOCK_DGRAM)
        s = socket.socket(family, kind, proto)
        if family == socket.AF_INET:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        with contextlib.suppress(OSError):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        self.sock: socket.socket = s
        self.addr: Any = addr
        self.send_errors = 0

    @property
    def target(self) -> tuple[str, int]:
        return self.addr[:2]

    def close(self) -> None:
        self.sock.close()


__all__ = ["UdpTarget", "resolve"]

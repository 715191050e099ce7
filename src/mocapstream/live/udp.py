"""UDP transport: a non-blocking socket drained by ``loop.add_reader`` with ``recv_into``.

The transport owns its socket loop and hands what it reads to an ``Intake`` (the receiver):
each datagram goes straight into the buffer the intake names (``receive_rows[row]``), is
stamped and passed to ``feed``, which says the row for the next one; ``end_batch`` closes the
wake-up.

Why not asyncio's datagram transport: the stock selector transport reads every datagram with a
fresh 256 KiB ``recvfrom``, about 7x the cost of draining into one preallocated buffer
(docs/RECEIVER.md, "Transports"). ``add_reader`` works the same on uvloop and on the stock
loop. Each wake-up drains up to ``max_batch`` datagrams, stamping each one with
``time.monotonic_ns()`` / ``time.time_ns()`` as it is read, before anything decodes it; the
receiver then runs its end-of-batch work (stats, wake-ups, callbacks) once per wake-up.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import os
import socket
import struct
import sys
import time
from collections.abc import Iterable, Sequence
from typing import Any, Protocol

from .source_filter import SourceFilter

log = logging.getLogger("mocapstream.live")

DEFAULT_PORT = 7012
DEFAULT_RCVBUF = 8 << 20
#: Larger than any UDP payload (65,507 IPv4 / 65,527 IPv6): the kernel never truncates into it.
RECV_BUFFER = 65536



class Intake(Protocol):
    """Where a transport delivers: the receiver's public way in."""

    @property
    def receive_rows(self) -> Sequence[memoryview]:
        """Buffers to receive datagrams into (each larger than any datagram)."""
        ...

    def feed(self, data: Any, nbytes: int, recv_mono_ns: int, recv_wall_ns: int) -> int:
        """``data[:nbytes]`` arrived at these times; returns the row for the next datagram."""
        ...

    def end_batch(self) -> None:
        """One wake-up's datagrams are all fed."""
        ...


def is_multicast(host: str) -> bool:
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_multicast
    except ValueError:
        return False


def _resolve(host: str, port: int) -> tuple[int, tuple]:
    """(family, sockaddr) for a bind address; '' and '0.0.0.0' mean every IPv4 interface."""
    if host in ("", "*"):
        host = "0.0.0.0"
    infos = socket.getaddrinfo(host, port, 0, socket.SOCK_DGRAM, 0, socket.AI_PASSIVE)
    family, _, _, _, sockaddr = infos[0]
    return family, sockaddr


def _interface_index(interface: str | int | None) -> int:
    if interface is None or interface == "":
        return 0
    if isinstance(interface, int) or str(interface).isdigit():
        return int(interface)
    return socket.if_nametoindex(str(interface))


def open_udp_socket(
    host: str,
    port: int,
    *,
    rcvbuf: int | None = DEFAULT_RCVBUF,
    multicast_interface: str | int | None = None,
    reuse_port: bool = False,
) -> tuple[socket.socket, dict]:
    """A bound, non-blocking UDP socket, and what was asked and granted.

    A multicast ``host`` joins that group (IPv4: ``multicast_interface`` is the local interface
    address, default any; IPv6: an interface name or index, default 0 = the kernel's choice) and
    binds the group's port. SO_BROADCAST is set so a broadcast stream (Axis Studio's default
    setting) arrives on a wildcard bind.
    """
    family, sockaddr = _resolve(host, port)
    group = host if is_multicast(host) else None
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        if group is not None or reuse_port:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if reuse_port and hasattr(socket, "SO_REUSEPORT"):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        if family == socket.AF_INET6:
            try:
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 0)
            except OSError:  # pragma: no cover - platforms without dual stack
                pass
        requested = granted = None
        if rcvbuf:
            requested = int(rcvbuf)
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, requested)
            except OSError as exc:  # pragma: no cover - the kernel refused outright
                log.warning("SO_RCVBUF %d refused: %s", requested, exc)
        granted = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        if requested and granted < requested:
            log.info(
                "receive buffer: asked %d bytes, the kernel granted %d (raise net.core.rmem_max "
                "to hold more datagrams across event-loop stalls)",
                requested,
                granted,
            )
        if group is None:
            sock.bind(sockaddr)
        else:
            # Linux filters by the bound address: bind the group. Windows cannot bind it.
            bind_host = group
            if sys.platform == "win32":
                bind_host = "::" if family == socket.AF_INET6 else ""
            if family == socket.AF_INET6:
                ifindex = _interface_index(multicast_interface) or sockaddr[3]
                sock.bind((bind_host.split("%", 1)[0], sockaddr[1], 0, ifindex))
                mreq = socket.inet_pton(socket.AF_INET6, group.split("%", 1)[0]) + struct.pack(
                    "@I", ifindex
                )
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP, mreq)
            else:
                sock.bind((bind_host, sockaddr[1]))
                iface = socket.inet_aton(str(multicast_interface or "0.0.0.0"))
                mreq = socket.inet_aton(group) + iface
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        sock.setblocking(False)
    except BaseException:
        sock.close()
        raise
    bound = sock.getsockname()
    info = {
        "transport": "udp",
        "family": "ipv6" if family == socket.AF_INET6 else "ipv4",
        "address": [bound[0], bound[1]],
        "multicast_group": group,
        "rcvbuf_requested": requested,
        "rcvbuf_granted": granted,
    }
    return sock, info


def kernel_drops(sock: socket.socket) -> int | None:
    """Datagrams the kernel dropped for ``sock`` because its receive buffer was full.

    Linux counts them per socket in ``/proc/net/udp`` (and ``udp6``), found by the socket's
    inode; None where that is not available. This is the loss a receiver cannot see in frame
    numbers alone: it says *where* the missing frames went.
    """
    try:
        inode = str(os.fstat(sock.fileno()).st_ino)
    except OSError:
        return None
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            with open(table, encoding="ascii") as f:
                next(f, None)  # the column titles
                for line in f:
                    cols = line.split()
                    if len(cols) >= 13 and cols[9] == inode:
                        return int(cols[12])
        except (OSError, ValueError):
            continue
    return None


class UdpTransport:
    """Owns the socket and its loop: per wake-up, up to ``max_batch`` datagrams are received
    into ``intake.receive_rows``, stamped (``time.monotonic_ns()`` then ``time.time_ns()``)
    as each is read and fed to ``intake.feed``; then ``intake.end_batch()``."""

    def __init__(
        self,
        host: str,
        port: int,
        intake: Intake,
        *,
        rcvbuf: int | None = DEFAULT_RCVBUF,
        sources: SourceFilter | Iterable[str] | None = None,
        multicast_interface: str | int | None = None,
        reuse_port: bool = False,
        max_batch: int = 256,
    ) -> None:
        self.host, self.port = host, int(port)
        self._intake: Intake | None = intake
        self._rcvbuf = rcvbuf
        self._filter = SourceFilter.of(sources)
        self._multicast_interface = multicast_interface
        self._reuse_port = reuse_port
        self._max_batch = int(max_batch)
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.info: dict = {}
        self.datagrams = 0
        self.bytes = 0
        self.filtered = 0
        self.batches = 0
        self.socket_errors = 0
        self._error_kinds: set[str] = set()

    @property
    def bound_address(self) -> tuple[str, int] | None:
        if self._sock is None:
            return None
        name = self._sock.getsockname()
        return (name[0], name[1])

    def open(self, loop: asyncio.AbstractEventLoop) -> None:
        self._sock, self.info = open_udp_socket(
            self.host,
            self.port,
            rcvbuf=self._rcvbuf,
            multicast_interface=self._multicast_interface,
            reuse_port=self._reuse_port,
        )
        self._loop = loop
        drain = self._drain if self._filter is None else self._drain_filtered
        loop.add_reader(self._sock.fileno(), drain)

    def close(self) -> None:
        sock, self._sock = self._sock, None
        # the intake is the receiver, which holds this transport: dropped, so no cycle
        # outlives close
        self._intake = None
        if sock is None:
            return
        if self._loop is not None and not self._loop.is_closed():
            self._loop.remove_reader(sock.fileno())
        sock.close()

    def _socket_error(self, exc: OSError) -> None:
        self.socket_errors += 1
        kind = type(exc).__name__
        if kind not in self._error_kinds:
            self._error_kinds.add(kind)
            log.warning("UDP receive error (%s): %s; counted, receiving on", kind, exc)

    def _say_refused(self, address: str, source_filter: SourceFilter) -> None:
        if source_filter.refused_other:
            log.warning("UDP datagrams from more than %d unlisted senders: further ones are "
                        "counted together (stats: filtered_other)", len(source_filter.refused_from))
        else:
            log.warning("UDP datagrams from %s dropped: not in allow-from (%s); further ones "
                        "counted (stats: filtered_from)", address, source_filter.describe())

    def _drain(self) -> None:
        sock, intake = self._sock, self._intake
        if sock is None or intake is None:
            return
        recv_into, rows, feed = sock.recv_into, intake.receive_rows, intake.feed
        mono, wall = time.monotonic_ns, time.time_ns
        row = count = nbytes = 0
        for _ in range(self._max_batch):
            buf = rows[row]
            try:
                n = recv_into(buf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # e.g. ICMP port unreachable surfaced on some platforms
                self._socket_error(exc)
                break
            count += 1
            nbytes += n
            row = feed(buf, n, mono(), wall())
        self.datagrams += count
        self.bytes += nbytes
        self.batches += 1
        intake.end_batch()

    def _drain_filtered(self) -> None:
        sock, intake = self._sock, self._intake
        if sock is None or intake is None:
            return
        recvfrom_into, rows, feed = sock.recvfrom_into, intake.receive_rows, intake.feed
        source_filter = self._filter
        assert source_filter is not None
        allows = source_filter.allows
        mono, wall = time.monotonic_ns, time.time_ns
        row = count = nbytes = 0
        for _ in range(self._max_batch):
            buf = rows[row]
            try:
                n, addr = recvfrom_into(buf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                self._socket_error(exc)
                break
            tm, tw = mono(), wall()
            count += 1
            nbytes += n
            if not allows(addr[0]):
                self.filtered += 1
                said = source_filter.refused(addr[0])
                if said is not None:
                    self._say_refused(said, source_filter)
                continue
            row = feed(buf, n, tm, tw)
        self.datagrams += count
        self.bytes += nbytes
        self.batches += 1
        intake.end_batch()

    def stats(self) -> dict:
        return {
            **self.info,
            "datagrams": self.datagrams,
            "bytes": self.bytes,
            "filtered": self.filtered,
            **({} if self._filter is None else self._filter.stats()),
            "batches": self.batches,
            "socket_errors": self.socket_errors,
            "kernel_drops": None if self._sock is None else kernel_drops(self._sock),
        }


__all__ = [
    "DEFAULT_PORT",
    "DEFAULT_RCVBUF",
    "RECV_BUFFER",
    "Intake",
    "UdpTransport",
    "is_multicast",
    "kernel_drops",
    "open_udp_socket",
]

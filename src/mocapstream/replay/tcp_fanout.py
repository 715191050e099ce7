"""TCP fan-out: every connected client gets every packet, and no client can stall another.

The event loop accepts clients and reads what they send: MocapApi's commands over the same
connection, answered by ``control.ClientControl`` when the fan-out has a ``control`` factory
(else drained and dropped); the sending thread writes to each client's non-blocking socket,
and queues each packet to the server's take while one is recording (``control.Takes``). A
per-client lock keeps a reply frame and the data packets whole on the wire. A client has its
own bounded buffer of bytes the kernel did not take yet; when it is full that client's packets
are dropped and counted (only whole packets, so its byte stream stays well framed), and a client
that stays full for ``stall_s`` is disconnected. The others are unaffected.
"""

from __future__ import annotations

import asyncio
import contextlib
import queue
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from .errors import ReplayError
from .net import resolve

#: Bytes a TCP client may have pending in user space before its packets are dropped.
TCP_CLIENT_BUFFER = 4 << 20


class TcpClient:
    """One connected client: a non-blocking socket and the bytes it has not taken yet."""

    def __init__(self, sock: socket.socket, address: Any, limit: int) -> None:
        self.sock = sock
        self.address = address
        self.limit = limit
        self.pending: deque[memoryview] = deque()
        self.pending_bytes = 0
        self.packets = 0
        self.dropped = 0
        self.full_since: float | None = None
        self.closed = False
        self.released = False
        self.reading = False
        self.bytes_received = 0
        self.loop: asyncio.AbstractEventLoop | None = None
        self.reason: str | None = None
        self.lock = threading.Lock()  # the sending thread's packets vs. the loop's replies
        self.paused = False  # StopCapture: packets are not sent to this client
        self.paused_packets = 0
        self.control: Any = None

    def set_paused(self, paused: bool) -> None:
        """StopCapture / StartCapture: once this returns, no packet goes out (or all do)."""
        with self.lock:
            self.paused = paused

    def send_reply(self, frame: bytes) -> None:
        """Queue a reply frame (event loop), after whatever is pending: never dropped; a client
        that reads no replies at all is closed once its buffer is full."""
        with self.lock:
            if self.closed:
                return
            if self.pending_bytes + len(frame) > self.limit + (1 << 20):
                self.close("it reads neither frames nor replies")
                return
            self.pending.append(memoryview(frame))
            self.pending_bytes += len(frame)
            self._flush()

    def flush(self) -> None:
        with self.lock:
            self._flush()

    def _flush(self) -> None:
        while self.pending and not self.closed:
            head = self.pending[0]
            try:
                n = self.sock.send(head)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self.close(f"send failed: {exc.strerror or exc}")
                return
            self.pending_bytes -= n
            if n == len(head):
                self.pending.popleft()
            else:
                self.pending[0] = head[n:]
                return

    def push(self, packet: bytes, now: float, stall_s: float | None) -> None:
        with self.lock:
            self._push(packet, now, stall_s)

    def _push(self, packet: bytes, now: float, stall_s: float | None) -> None:
        self._flush()
        if self.closed:
            return
        if self.paused:
            self.paused_packets += 1
            return
        if self.pending_bytes + len(packet) > self.limit:
            self.dropped += 1
            if self.full_since is None:
                self.full_since = now
            elif stall_s is not None and now - self.full_since > stall_s:
                self.close(f"stalled: its buffer stayed full for {stall_s:g} s")
            return
        self.full_since = None
        self.packets += 1
        if self.pending:
            self.pending.append(memoryview(packet))
            self.pending_bytes += len(packet)
            return
        try:
            n = self.sock.send(packet)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as exc:
            self.close(f"send failed: {exc.strerror or exc}")
            return
        if n < len(packet):
            self.pending.append(memoryview(packet)[n:])
            self.pending_bytes += len(packet) - n

    def close(self, reason: str) -> None:
        """Mark closed and shut the connection down (any thread). The descriptor itself is
        closed by ``release`` on the event loop, once the sending thread has let go of it, so
        that no thread ever writes to a descriptor number the OS has reused."""
        if not self.closed:
            self.closed = True
            self.reason = reason
            with contextlib.suppress(OSError):
                self.sock.shutdown(socket.SHUT_RDWR)

    def release(self, loop: asyncio.AbstractEventLoop | None) -> None:
        if self.released:
            return
        self.released = True
        if loop is not None and self.reading:
            with contextlib.suppress(Exception):
                loop.remove_reader(self.sock.fileno())
        self.reading = False
        self.sock.close()

    def drain_input(self) -> None:
        """Read what the client sends (its commands answered, anything else dropped), so it
        never blocks on a full buffer; notice a client that left (a take it started goes on:
        recording is the server's). Runs on the event loop (``add_reader``)."""
        while not self.closed:
            try:
                data = self.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self.close(f"receive failed: {exc.strerror or exc}")
                return
            if not data:
                self.close("the client closed the connection")
                return
            self.bytes_received += len(data)
            if self.control is not None:
                for reply in self.control.feed(data):
                    self.send_reply(reply)
        if self.reading and self.loop is not None:  # closed: stop watching it (EOF stays readable)
            with contextlib.suppress(Exception):
                self.loop.remove_reader(self.sock.fileno())
            self.reading = False

    def as_dict(self) -> dict:
        addr = self.address
        return {
            "address": f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) else str(addr),
            "packets": self.packets,
            "dropped": self.dropped,
            "pending_bytes": self.pending_bytes,
            "bytes_received": self.bytes_received,
            "paused_packets": self.paused_packets,
            "closed": self.reason,
            **({} if self.control is None else {"commands": self.control.as_dict()}),
        }


class TcpFanout:
    """A listening socket and its clients. ``open`` binds (so a port in use fails at once);
    ``start(loop)`` accepts on the event loop; ``push`` (the sending thread) writes a packet to
    every client; ``close`` ends everything."""

    def __init__(self, host: str, port: int, *, client_buffer: int = TCP_CLIENT_BUFFER,
                 stall_s: float | None = 10.0,
                 control: Callable[[TcpClient], Any] | None = None) -> None:
        self.host, self.port = host, port
        self.control = control
        self.controls: list[Any] = []  # every client's ClientControl, as accepted (event loop)
        self.takes: Any = None  # the server's control.Takes (with ``control``)
        self._recorder: Any = None  # the take recording: every packet pushed is queued to it
        self._recorder_lock = threading.Lock()
        self.client_buffer = int(client_buffer)
        self.stall_s = stall_s
        self.sock: socket.socket | None = None
        self.address: tuple[str, int] | None = None
        self.all_clients: list[TcpClient] = []
        self._clients: list[TcpClient] = []  # the sending thread's: open ones
        self._new: queue.SimpleQueue[TcpClient] = queue.SimpleQueue()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._task: asyncio.Task | None = None

    def open(self) -> None:
        family, kind, proto, _, addr = resolve(self.host, self.port, socket.SOCK_STREAM,
                                               passive=True)
        s = socket.socket(family, kind, proto)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
            s.listen(64)
        except OSError as exc:
            s.close()
            raise ReplayError(
                f"cannot listen on TCP {self.host}:{self.port}: {exc.strerror or exc}"
            ) from None
        s.setblocking(False)
        self.sock = s
        self.address = tuple(s.getsockname()[:2])

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._task = asyncio.ensure_future(self._accept())

    async def stop_accepting(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task

    async def _accept(self) -> None:
        assert self._loop is not None and self.sock is not None
        while True:
            try:
                conn, addr = await self._loop.sock_accept(self.sock)
            except asyncio.CancelledError:
                raise
            except OSError:
                await asyncio.sleep(0.05)  # e.g. out of file descriptors: try again shortly
                continue
            conn.setblocking(False)
            with contextlib.suppress(OSError):
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            client = TcpClient(conn, addr, self.client_buffer)
            client.loop = self._loop
            if self.control is not None:
                client.control = self.control(client)
                self.controls.append(client.control)
            self._loop.add_reader(conn.fileno(), client.drain_input)
            client.reading = True
            self._new.put(client)

    # --- the sending thread ----------------------------------------------------------------

    def take_new(self) -> int:
        """Adopt clients accepted since the last call, let go of closed ones; the number of
        open clients."""
        while True:
            try:
                c = self._new.get_nowait()
            except queue.Empty:
                break
            self._clients.append(c)
            self.all_clients.append(c)
        if any(c.closed for c in self._clients):
            for c in self._clients:
                if c.closed and self._loop is not None:
                    with contextlib.suppress(RuntimeError):  # loop closed: close() does it
                        self._loop.call_soon_threadsafe(c.release, self._loop)
            self._clients = [c for c in self._clients if not c.closed]
        return len(self._clients)

    def set_recorder(self, recorder: Any) -> None:
        """Start (or, with None, stop) queuing every packet pushed to ``recorder`` (any thread:
        once this returns, no packet goes to the previous one)."""
        with self._recorder_lock:
            self._recorder = recorder

    def push(self, packet: bytes) -> None:
        if self._recorder is not None:  # recording is the server's: clients or none
            with self._recorder_lock:
                if self._recorder is not None:
                    self._recorder.put(packet)
        if self._clients:
            now = time.monotonic()
            for c in self._clients:
                c.push(packet, now, self.stall_s)

    @property
    def busy(self) -> bool:
        """Whether a client still has bytes pending."""
        return any(c.pending and not c.closed for c in self._clients)

    def flush(self) -> None:
        for c in self._clients:
            c.flush()

    # --- any thread ------------------------------------------------------------------------

    @property
    def open_clients(self) -> int:
        return sum(1 for c in self.all_clients if not c.closed) + self._new.qsize()

    def close(self) -> None:
        while True:
            try:
                self.all_clients.append(self._new.get_nowait())
            except queue.Empty:
                break
        for c in self.all_clients:
            c.close("server closed")
            c.release(self._loop)
        if self.takes is not None:
            self.takes.close_now("the server closed")
        if self.sock is not None:
            self.sock.close()

    def as_dict(self) -> dict:
        host, port = self.address or ("?", 0)
        out = {
            "listen": f"{host}:{port}",
            "clients_total": len(self.all_clients),
            "clients_now": self.open_clients,
            "clients": [c.as_dict() for c in self.all_clients],
        }
        if self.control is not None:
            from .control import totals

            out["commands"] = totals(list(self.controls), self.takes)
        return out


__all__ = ["TCP_CLIENT_BUFFER", "TcpClient", "TcpFanout"]

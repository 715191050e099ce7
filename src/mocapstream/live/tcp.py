"""TCP transport: connect, cut the byte stream into frames with the codecs' Framer, reconnect.

Reconnection uses capped exponential backoff (default 0.1 s doubling to 5 s); the delay resets
once a connection has delivered data, so a server that keeps accepting and dropping does not get
hammered. Every state change (``connecting``, ``connected``, ``lost`` with a reason, ``closed``)
is kept in ``stats()``, logged at INFO, and passed to an optional ``on_state(state, reason)``.

A server that accepts and then sends nothing for ``idle_timeout`` seconds (default 5) is treated
as lost: the idle timeout is counted, the connection closed, and the client reconnects with
backoff (Axis Studio accepts connections before broadcasting is switched on, so reconnecting is
the useful reaction; the counter and the state make it visible).

Remote commands (docs/PROTOCOL.md, "Remote commands") share the connection: ``send(frame)``
writes one, and the command frames the framer cuts from the stream (replies, notifications)
go to ``on_command(frame)``, not to the intake.

Receive timestamps: every frame completed by one ``recv`` carries that ``recv``'s time. Frames
go to the receiver through the same ``udp.Intake`` interface as datagrams (``feed``, then
``end_batch`` once per ``recv``).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .udp import Intake

log = logging.getLogger("mocapstream.live")

StateCallback = Callable[[str, str], None]

READ_BUFFER = 256 * 1024


class _FramerErrors:
    """Turns whatever the framer keeps in ``errors`` (list of kinds or a counter) into deltas."""

    def __init__(self) -> None:
        self.seen: dict[str, int] = {}
        self.list_len = 0

    def delta(self, errors: Any) -> dict[str, int]:
        if errors is None:
            return {}
        if isinstance(errors, dict):
            out = {}
            for kind, n in errors.items():
                k = getattr(kind, "kind", kind)
                d = int(n) - self.seen.get(k, 0)
                if d > 0:
                    out[k] = d
                    self.seen[k] = int(n)
            return out
        items = list(errors)
        new = items[self.list_len :]
        self.list_len = len(items)
        out: dict[str, int] = {}
        for e in new:
            k = getattr(e, "kind", e)
            out[str(k)] = out.get(str(k), 0) + 1
        return out


class _Protocol(asyncio.BufferedProtocol):
    def __init__(self, client: TcpClient) -> None:
        self.client = client
        self.transport: asyncio.Transport | None = None
        self.lost: asyncio.Future = asyncio.get_running_loop().create_future()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def get_buffer(self, sizehint: int) -> memoryview:
        return self.client._mv

    def buffer_updated(self, nbytes: int) -> None:
        self.client._received(nbytes, time.monotonic_ns(), time.time_ns())

    def eof_received(self) -> bool:
        return False  # close the transport

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.lost.done():
            self.lost.set_result(exc)


class TcpClient:
    """One outgoing TCP connection, kept up while the receiver runs."""

    def __init__(
        self,
        host: str,
        port: int,
        framer_factory: Callable[[], Any],
        intake: Intake,
        malformed: Callable[[str, str, int], None],
        *,
        idle_timeout: float | None = 5.0,
        backoff_initial: float = 0.1,
        backoff_max: float = 5.0,
        on_state: StateCallback | None = None,
        on_command: Callable[[bytes], None] | None = None,
    ) -> None:
        self.host, self.port = host, int(port)
        self._on_command = on_command
        self.commands_sent = 0
        self.command_frames = 0
        self._framer_factory = framer_factory
        self._intake: Intake | None = intake
        self._malformed = malformed
        self.idle_timeout = idle_timeout
        self.backoff_initial = backoff_initial
        self.backoff_max = backoff_max
        self._on_state = on_state
        self._buf = bytearray(READ_BUFFER)
        self._mv = memoryview(self._buf)
        self._framer: Any = None
        self._framer_errors = _FramerErrors()
        self._task: asyncio.Task | None = None
        self._transport: asyncio.Transport | None = None
        self._last_data = 0.0
        self._got_data = False
        self._closing = False
        self.state = "idle"
        self.reason = ""
        self.state_changes: list[tuple[float, str, str]] = []  # (wall time s, state, reason)
        self.connects = 0
        self.connect_failures = 0
        self.disconnects = 0
        self.idle_timeouts = 0
        self.cut_mid_frame = 0
        self.bytes = 0
        self.reads = 0
        self.skipped_bytes = 0
        self._framer_skipped = 0
        self._stamps = (0, 0)  # receive times of the last read
        self.backoff = backoff_initial
        self._state_event = asyncio.Event()

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="mocapstream-tcp")

    async def close(self) -> None:
        self._closing = True
        if self._transport is not None:
            self._transport.abort()
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError as exc:
                # the task keeps this exception, whose traceback holds this frame and so the
                # caller's (the receiver's close): without it the receiver outlives its close
                # until a garbage collection (Python 3.13)
                exc.__traceback__ = None
            self._task = None
        self._set_state("closed", "receiver closed")
        # the intake is the receiver, which holds this client: dropped, so no cycle outlives
        # close (the on_state callback too)
        self._intake = self._on_state = self._on_command = None

    def _set_state(self, state: str, reason: str = "") -> None:
        if state == self.state and reason == self.reason:
            return
        self.state, self.reason = state, reason
        self.state_changes.append((time.time(), state, reason))
        del self.state_changes[:-50]
        log.info(
            "tcp %s:%d %s%s", self.host, self.port, state, f" ({reason})" if reason else ""
        )
        self._state_event.set()
        self._state_event = asyncio.Event()
        if self._on_state is not None:
            try:
                self._on_state(state, reason)
            except Exception:  # a user's callback must not stop reconnecting
                log.exception("on_state callback failed")

    async def wait_state(self, state: str, timeout: float | None = None) -> None:
        """Wait until the client reaches ``state`` (tests and tools)."""

        async def _wait() -> None:
            while self.state != state:
                await self._state_event.wait()

        await asyncio.wait_for(_wait(), timeout)

    # -- data ---------------------------------------------------------------------------------
    def _received(self, nbytes: int, recv_mono_ns: int, recv_wall_ns: int) -> None:
        self._last_data = time.monotonic()
        self._got_data = True
        self.bytes += nbytes
        self.reads += 1
        self._stamps = (recv_mono_ns, recv_wall_ns)
        framer = self._framer
        frames = framer.feed(self._mv[:nbytes])
        if getattr(framer, "commands", None):
            self._commands(framer.take_commands())
        intake = self._intake
        if intake is None:
            return
        feed = intake.feed
        for frame in frames:
            feed(frame, len(frame), recv_mono_ns, recv_wall_ns)
        self._account_framer()
        intake.end_batch()

    def _commands(self, frames: list[bytes]) -> None:
        self.command_frames += len(frames)
        on_command = self._on_command
        if on_command is None:
            return
        for frame in frames:
            try:
                on_command(frame)
            except Exception:  # a reply handler must not stop the stream
                log.exception("command reply handler failed")

    def send(self, frame: bytes) -> None:
        """Write ``frame`` (a command) on the connection; ConnectionError when not connected."""
        transport = self._transport
        if transport is None or transport.is_closing():
            raise ConnectionError(f"tcp {self.host}:{self.port} is not connected ({self.state})")
        transport.write(frame)
        self.commands_sent += 1

    def _account_framer(self) -> None:
        framer = self._framer
        if framer is None:
            return
        for kind, n in self._framer_errors.delta(getattr(framer, "errors", None)).items():
            self._malformed(kind, f"TCP stream resynchronised after {kind} bytes", n)
        skipped = int(getattr(framer, "skipped_bytes", 0))
        new = max(0, skipped - self._framer_skipped)
        if new and not self.skipped_bytes:
            log.warning(
                "tcp %s:%d: skipped %d bytes that are not a frame (resynchronised); further "
                "skipped bytes are counted in stats (skipped_bytes), not logged",
                self.host,
                self.port,
                new,
            )
        self.skipped_bytes += new
        self._framer_skipped = skipped

    # -- connection loop ----------------------------------------------------------------------
    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while not self._closing:
            self._set_state("connecting", f"{self.host}:{self.port}")
            try:
                transport, proto = await loop.create_connection(
                    lambda: _Protocol(self), self.host, self.port
                )
            except (OSError, UnicodeError) as exc:  # UnicodeError: a host name IDNA rejects
                self.connect_failures += 1
                reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
                self._set_state("lost", f"connect failed: {reason}")
                await self._sleep_backoff()
                continue
            self._transport = transport  # type: ignore[assignment]
            self._framer = self._framer_factory()
            self._framer_errors = _FramerErrors()
            self._framer_skipped = 0
            self._got_data = False
            self._last_data = time.monotonic()
            self.connects += 1
            self._set_state("connected", f"{self.host}:{self.port}")
            reason = await self._watch(proto)
            self._transport = None
            transport.abort()
            self.disconnects += 1
            if self._closing:
                break
            finish = getattr(self._framer, "finish", None)
            if finish is not None:  # a whole frame the framer waited on to tell: take it now
                frames = finish()
                intake = self._intake
                if intake is not None and frames:
                    for frame in frames:
                        intake.feed(frame, len(frame), *self._stamps)
                    intake.end_batch()
            held = int(getattr(self._framer, "buffered", 0) or 0)
            if held:
                self.cut_mid_frame += 1
                self._malformed(
                    "cut-mid-frame", f"TCP connection ended with {held} bytes of a frame held", 1
                )
            self._account_framer()
            if self._got_data:
                self.backoff = self.backoff_initial
            self._set_state("lost", reason)
            await self._sleep_backoff()

    async def _watch(self, proto: _Protocol) -> str:
        """Wait for the connection to end; returns why."""
        while True:
            timeout = None
            if self.idle_timeout is not None:
                timeout = self._last_data + self.idle_timeout - time.monotonic()
                if timeout <= 0:
                    self.idle_timeouts += 1
                    if self._got_data:
                        return f"idle: no data for {self.idle_timeout:g} s"
                    return f"idle: server accepted but sent nothing for {self.idle_timeout:g} s"
            done, _ = await asyncio.wait({proto.lost}, timeout=timeout)
            if done:
                exc = proto.lost.result()
                if exc is None:
                    return "server closed the connection"
                return f"connection error: {getattr(exc, 'strerror', None) or exc}"

    async def _sleep_backoff(self) -> None:
        delay = self.backoff
        self.backoff = min(self.backoff_max, self.backoff * 2)
        await asyncio.sleep(delay)

    def stats(self) -> dict:
        return {
            "transport": "tcp",
            "address": [self.host, self.port],
            "state": self.state,
            "reason": self.reason,
            "connects": self.connects,
            "connect_failures": self.connect_failures,
            "disconnects": self.disconnects,
            "idle_timeouts": self.idle_timeouts,
            "cut_mid_frame": self.cut_mid_frame,
            "bytes": self.bytes,
            "reads": self.reads,
            "skipped_bytes": self.skipped_bytes,
            "commands_sent": self.commands_sent,
            "command_frames": self.command_frames,
            "next_backoff_s": self.backoff,
            "state_changes": [
                {"time": round(t, 3), "state": s, "reason": r} for t, s, r in self.state_changes
            ],
        }


__all__ = ["TcpClient"]

"""Remote commands to Axis Studio (or our replay server) over the receiver's TCP connection.

MocapApi's protocol (docs/PROTOCOL.md, "Remote commands"): a command carries a per-client
``Index``; the peer answers with a Response then a Result of the same Index (``Code`` 0 is
success, our reading; anything else a failure) and may send notifications (``RecordStarted``,
``RecordFinished``). ``RemoteControl`` numbers the commands, matches the replies and keeps the
notifications for whoever awaits or iterates them. Commands travel over TCP only.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import Counter, deque
from collections.abc import AsyncIterator, Callable
from typing import Any

from ..codecs import command as cmd
from ..codecs.errors import DecodeError
from ..errors import MocapstreamError

log = logging.getLogger("mocapstream.live")

#: Notifications kept for ``wait_notification`` (older ones are dropped).
NOTIFY_BACKLOG = 256


class CommandError(MocapstreamError):
    """A remote command that did not succeed."""


class NoCommandChannel(CommandError):
    """Commands need the TCP connection: over UDP MocapApi sends none, and none can be sent."""


class CommandTimeout(CommandError, TimeoutError):
    """No Result came back in time (``response``: whether the Response did)."""

    def __init__(self, message: str, *, response: bool = False) -> None:
        super().__init__(message)
        self.response = response


class CommandFailed(CommandError):
    """A Result with a failure code; ``result`` is that Result."""

    def __init__(self, result: cmd.Result) -> None:
        super().__init__(f"{result.command} failed: code {result.code}: {result.message}")
        self.result = result


class RemoteControl:
    """Commands and replies on one TCP connection; ``send(frame)`` writes a frame to it."""

    def __init__(self, send: Callable[[bytes], None]) -> None:
        self._send: Callable[[bytes], None] | None = send
        self._index = 0
        self._pending: dict[int, tuple[str, asyncio.Future, asyncio.Future]] = {}
        self.notes: deque[cmd.Notify] = deque(maxlen=NOTIFY_BACKLOG)
        self._note_event = asyncio.Event()
        self._queues: set[asyncio.Queue] = set()
        self.sent: Counter[str] = Counter()
        self.replies: Counter[str] = Counter()
        self.errors: Counter[str] = Counter()
        self.unmatched = 0

    def next_index(self) -> int:
        self._index = (self._index + 1) & 0xFFFFFFFF
        return self._index

    async def command(self, name: str, *, timeout: float | None = 5.0, check: bool = True,
                      **fields: Any) -> cmd.Result:
        """Send ``name`` with ``fields``; the Result. Raises CommandTimeout, or CommandFailed
        for a failure code when ``check``."""
        loop = asyncio.get_running_loop()
        index = self.next_index()
        try:  # before anything is pending: fields JSON cannot carry leave nothing behind
            frame = cmd.encode_message(cmd.Command(name, index, time.time(), fields))
        except (TypeError, ValueError) as exc:
            raise CommandError(f"{name}: its fields cannot be sent ({exc})") from None
        response, result = loop.create_future(), loop.create_future()
        self._pending[index] = (name, response, result)
        try:
            if self._send is None:
                raise CommandError(f"{name}: the receiver is closed")
            try:
                self._send(frame)
            except ConnectionError as exc:
                raise CommandError(f"{name}: {exc}") from None
            self.sent[name] += 1
            try:
                res: cmd.Result = await asyncio.wait_for(asyncio.shield(result), timeout)
            except asyncio.TimeoutError:
                raise CommandTimeout(
                    f"{name}: no Result in {timeout:g} s"
                    f"{' (its Response came)' if response.done() else ' (nor a Response)'}",
                    response=response.done()) from None
        finally:
            self._pending.pop(index, None)
        if check and not res.ok:
            raise CommandFailed(res)
        return res

    def received(self, frame: bytes) -> None:
        """A command frame the framer cut from the TCP stream (the event loop)."""
        try:
            msg = cmd.decode_message(frame)
        except DecodeError as exc:
            self.errors[exc.kind] += 1
            return
        self.replies[type(msg).__name__] += 1
        if isinstance(msg, cmd.Notify):
            self.notes.append(msg)
            self._note_event.set()
            self._note_event = asyncio.Event()
            for q in self._queues:
                q.put_nowait(msg)
            return
        if isinstance(msg, (cmd.Response, cmd.Result)):
            entry = self._pending.get(msg.index)
            if entry is None or entry[0] != msg.command:
                self.unmatched += 1
                return
            fut = entry[1] if isinstance(msg, cmd.Response) else entry[2]
            if not fut.done():
                fut.set_result(msg)
            if isinstance(msg, cmd.Result) and not entry[1].done():
                entry[1].set_result(None)  # a peer that sends no Response: the Result is enough
            return
        self.unmatched += 1

    async def wait_notification(self, event: str | None = None, *,
                                timeout: float | None = 5.0, after: int = 0) -> cmd.Notify:
        """The first notification (of ``event``, if given) among those kept, skipping the
        first ``after`` of them, waiting up to ``timeout`` s for one."""

        async def _wait() -> cmd.Notify:
            while True:
                for n in list(self.notes)[after:]:
                    if event is None or n.event == event:
                        return n
                await self._note_event.wait()

        try:
            return await asyncio.wait_for(_wait(), timeout)
        except asyncio.TimeoutError:
            raise CommandTimeout(f"no {event or 'notification'} in {timeout:g} s") from None

    def notifications(self) -> AsyncIterator[cmd.Notify]:
        """Every notification from this call on, as it arrives (the queue exists from the
        call, not from the first ``__anext__``: none arriving in between is missed)."""
        q: asyncio.Queue = asyncio.Queue()
        self._queues.add(q)

        async def follow() -> AsyncIterator[cmd.Notify]:
            try:
                while True:
                    yield await q.get()
            finally:
                self._queues.discard(q)

        return follow()

    def connection_lost(self, reason: str) -> None:
        """The connection the pending commands went out on is gone: no reply will come on it,
        so they fail now (a CommandError naming ``reason``) instead of at their timeout."""
        self._fail_pending(reason)

    def close(self, reason: str) -> None:
        """Fail what is pending and drop the sender (the receiver: no cycle outlives close)."""
        self._send = None
        self._fail_pending(reason)

    def _fail_pending(self, reason: str) -> None:
        for name, _, result in self._pending.values():
            if not result.done():
                result.set_exception(CommandError(f"{name}: {reason}"))
                with contextlib.suppress(BaseException):
                    result.exception()  # retrieved: no "never retrieved" warning
        self._pending.clear()

    def stats(self) -> dict:
        return {"sent": dict(self.sent), "received": dict(self.replies),
                "errors": dict(self.errors), "unmatched": self.unmatched,
                "pending": len(self._pending)}


__all__ = ["NOTIFY_BACKLOG", "CommandError", "CommandFailed", "CommandTimeout",
           "NoCommandChannel", "RemoteControl"]

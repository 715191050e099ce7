"""Nothing succeeds silently: what a live command says, once, when its source looks wrong.

* nothing has arrived ``NOTHING_AFTER_S`` seconds after the start: name the address and the
  likely cause (no sender, wrong port, no publisher bound there, a server not running);
* packets refused for their start token carry another known format's token
  (``Receiver.stats()["receiver"]["looks_like"]``): say which ``--format`` to pass.

Notices go through the ``mocapstream`` logger, whose handler (``cli.main``) writes them off the
event loop: a stderr nobody reads never stalls a receiver.
"""

from __future__ import annotations

import logging
import time
from typing import Any

#: Seconds without a single frame before a live command says so.
NOTHING_AFTER_S = 3.0

log = logging.getLogger("mocapstream.cli")


class Notices:
    """``check(stats)`` on each refresh; each notice is said at most once."""

    def __init__(self, command: str, source: str, *, wire_format: str = "",
                 after_s: float = NOTHING_AFTER_S) -> None:
        self.command = command
        self.source = source  # udp://HOST:PORT, tcp://HOST:PORT, a ZeroMQ URL or lsl:QUERY
        self.wire_format = wire_format
        self.after_s = after_s
        self.started = time.monotonic()
        self.said: dict[str, str] = {}  # notice kind -> what was said

    def _say(self, key: str, text: str) -> None:
        if key not in self.said:
            self.said[key] = text
            log.warning("mocapstream %s: %s", self.command, text)

    def check(self, stats: dict, now: float | None = None) -> None:
        receiver = stats.get("receiver", stats)
        frames = receiver.get("frames", stats.get("received", 0)) or 0
        looks_like = receiver.get("looks_like") or []
        if looks_like and not frames:
            other = looks_like[0]
            also = f" (or {', '.join(looks_like[1:])})" if len(looks_like) > 1 else ""
            self._say("format", f"packets on {self.source} are not {self.wire_format}: they "
                      f"start like {other}; pass --format {other}{also}")
        now = time.monotonic() if now is None else now
        if not frames and now - self.started >= self.after_s:
            self._say("nothing", self._nothing(receiver))

    def _nothing(self, receiver: dict) -> str:
        waited = f"nothing has arrived from {self.source} after {self.after_s:g} s"
        scheme = self.source.split("://", 1)[0]
        if scheme == "udp":
            udp = receiver.get("udp") or {}
            filtered = udp.get("filtered", 0) or 0
            datagrams = (udp.get("datagrams", 0) or 0) - filtered
            if filtered:  # the sender is there, but not the one --allow-from names
                named = list(udp.get("filtered_from") or {})
                more = len(named) - 3 + (1 if udp.get("filtered_other") else 0)
                senders = ", ".join(named[:3]) + (f" and {more} more" if more > 0 else "")
                allowed = ", ".join(udp.get("allow_from") or [])
                undecoded = (f" and {datagrams} that did not decode (check --format and "
                             "--skeleton)") if datagrams else ""
                return (f"{waited} but {filtered} datagrams from senders not in --allow-from "
                        f"({allowed}): {senders or 'others'}{undecoded}; is --allow-from the "
                        "suit PC's address?")
            if datagrams:
                return (f"{waited} but {datagrams} datagrams that did not decode; check "
                        "--format and --skeleton")
            port = self.source.rsplit(":", 1)[-1]
            return (f"{waited}; is the sender streaming to UDP port {port} of this machine "
                    "(Axis Studio: broadcasting on, UDP, that port)? a firewall may drop it")
        if scheme == "tcp" and "tcp" in receiver:
            tcp = receiver.get("tcp") or {}
            state = tcp.get("state", "")
            reason = f" ({state}: {tcp['reason']})" if tcp.get("reason") else ""
            return (f"{waited}{reason}; is the server running there with TCP broadcasting "
                    "on (Axis Studio's demos: port 7001)?")
        if self.source.startswith("lsl:"):
            return (f"{waited}; is an LSL outlet of that name or query pushing samples on this "
                    "network (mocapstream lsl on the receiving machine, its sender streaming)?")
        return (f"{waited}; is a publisher bound there (mocapstream publish --bind "
                f"{self.source}) and receiving a stream?")


def watch(notices: Notices, stats: Any, interval: float = 0.5) -> Any:
    """An asyncio task checking ``stats()`` every ``interval`` s (for loops the CLI does not
    own, like ``record``'s); cancel it when done."""
    import asyncio

    async def run() -> None:
        while True:
            await asyncio.sleep(interval)
            notices.check(stats())

    return asyncio.ensure_future(run())


__all__ = ["NOTHING_AFTER_S", "Notices", "watch"]

"""Publish frame records to other processes on a ZeroMQ PUB (XPUB) socket.

High-water marks, set on purpose: ZeroMQ's default SNDHWM of 1000 messages dropped 77-89 % of a
flooding publisher's messages here, silently. ``DEFAULT_HWM`` = 20,000 messages per subscriber:
about 8 s of 10 performers at 240 Hz sent one frame a message (the publisher batches whatever it
has at hand, so under load a message holds many frames and the queue spans far longer). At one
frame a message that is about 100 MB of queue for a subscriber that stops reading, but it is
counted in messages: were every message a full batch (256 frames, 1.24 MiB) it could reach
24 GiB; pass ``hwm=`` to trade memory for slack. (A subscriber bounds its own side in bytes:
see ``subscriber``.) Beyond it ZeroMQ drops, and subscribers count the loss from the per-topic
sequence numbers and frame numbers (see ``gaps.py``).

Security (``security.py``): ``curve_secret=`` + ``curve_allow=`` make the socket a CURVE server
that only clients whose public keys are in that directory get through; ``allow=`` admits only
those IP addresses. Either starts ZeroMQ's ZAP handler in a thread of a context of the
publisher's own; without them nothing is added to the publisher.

The socket is an XPUB so that ``wait_for_subscriber()`` can learn when a subscription arrived:
messages sent before that are lost by design of PUB/SUB (the "slow joiner").
"""

from __future__ import annotations

import ipaddress
import logging
import os
import threading
import time
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING
from urllib.parse import urlsplit

import numpy as np
import zmq

from ..record import FRAME_DTYPE
from .envelope import MAX_FRAMES_PER_MESSAGE, pack, topic

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from .security import ServerSecurity

DEFAULT_URL = "tcp://127.0.0.1:7020"
DEFAULT_HWM = 20_000
#: How long close() waits to hand queued messages to subscribers.
DEFAULT_LINGER_MS = 1000


def _is_loopback_url(url: str) -> bool:
    if not url.startswith("tcp://"):
        return url.startswith(("ipc://", "inproc://"))
    host = urlsplit(url).hostname or ""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # "*", an interface name, or a host name


class Publisher:
    """``Publisher(url)`` binds; ``publish(frames, name=...)`` sends every frame given.

    Binds only to loopback unless ``allow_remote=True`` (a plain PUB socket has no
    authentication) or CURVE is on (``curve_secret`` + ``curve_allow``): then any address.
    ``allow`` (IP addresses) refuses connections from others, with or without CURVE; refused
    handshakes are counted in ``stats()`` (``refused``...) and logged once per key or address.
    """

    def __init__(
        self,
        url: str = DEFAULT_URL,
        *,
        hwm: int = DEFAULT_HWM,
        allow_remote: bool = False,
        max_frames_per_message: int = MAX_FRAMES_PER_MESSAGE,
        context: zmq.Context | None = None,
        curve_secret: str | os.PathLike[str] | None = None,
        curve_allow: str | os.PathLike[str] | None = None,
        allow: Iterable[str] | None = None,
    ) -> None:
        self.security: ServerSecurity | None = None
        if curve_secret is not None or curve_allow is not None or allow is not None:
            from .security import ServerSecurity

            # key files read and checked here, before any socket (KeyFileError, ValueError)
            self.security = ServerSecurity(
                curve_secret=curve_secret, curve_allow=curve_allow, allow=allow
            )
        curve = self.security is not None and self.security.curve
        if not allow_remote and not curve and not _is_loopback_url(url):
            raise ValueError(
                f"{url} is not a loopback address: pass allow_remote=True (CLI: --bind-any) "
                "to publish to other machines, or secure it with curve_secret + curve_allow"
            )
        if not 1 <= max_frames_per_message <= MAX_FRAMES_PER_MESSAGE:
            raise ValueError(f"max_frames_per_message must be 1..{MAX_FRAMES_PER_MESSAGE}")
        self.max_frames_per_message = max_frames_per_message
        self.hwm = hwm
        # a ZAP handler is one per context: a secured publisher gets a context of its own
        self._own_ctx = self.security is not None and context is None
        self._ctx = context or (zmq.Context() if self._own_ctx else zmq.Context.instance())
        self._sock = self._ctx.socket(zmq.XPUB)
        self._sock.setsockopt(zmq.SNDHWM, hwm)
        self._sock.setsockopt(zmq.XPUB_VERBOSE, 1)  # see every subscribe, even repeated ones
        self._sock.setsockopt(zmq.LINGER, DEFAULT_LINGER_MS)
        if "[" in url:
            self._sock.setsockopt(zmq.IPV6, 1)
        try:
            if self.security is not None:
                self.security.attach(self._ctx, self._sock)  # before bind: no client slips by
            self._sock.bind(url)
        except (zmq.ZMQError, ValueError) as exc:
            self._close_now()
            if isinstance(exc, ValueError):
                raise
            raise OSError(exc.errno, f"cannot bind ZeroMQ publisher to {url}: {exc}") from None
        self.endpoint: str = self._sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self.pub_id = int.from_bytes(os.urandom(4), "little")
        self._seq: dict[int, int] = {}
        self._topics: dict[int, bytes] = {}
        self.frames_sent = 0
        self.messages_sent = 0
        self.subscriptions = 0
        self._closed = False

    def publish(self, frames: np.ndarray | np.void, name: str | Mapping[int, str] = "") -> int:
        """Send ``frames`` (one record or a batch, any avatars); returns messages sent.

        ``name`` is the avatar name, or a mapping avatar index -> name for mixed batches.
        """
        arr = np.asarray(frames)
        if arr.dtype != FRAME_DTYPE:
            raise TypeError(f"expected FRAME_DTYPE records, got dtype {arr.dtype}")
        arr = arr.reshape(-1)
        if len(arr) == 0:
            return 0
        avatars = arr["avatar"]
        first = int(avatars[0])
        if len(arr) == 1 or not np.any(avatars != first):
            return self._send_avatar(first, arr, name)
        sent = 0
        for a in np.unique(avatars).tolist():
            sent += self._send_avatar(a, arr[avatars == a], name)
        return sent

    def _send_avatar(self, avatar: int, arr: np.ndarray, name: str | Mapping[int, str]) -> int:
        if not isinstance(name, str):
            name = name.get(avatar, "")
        t = self._topics.get(avatar)
        if t is None:
            t = self._topics[avatar] = topic(avatar)
        seq = self._seq.get(avatar, 0)
        step = self.max_frames_per_message
        sock = self._sock
        sent = 0
        for i in range(0, len(arr), step):
            part = arr[i : i + step]
            payload = pack(part, avatar=avatar, name=name, pub=self.pub_id, seq=seq)
            sock.send_multipart((t, payload))
            seq += len(part)
            sent += 1
        self._seq[avatar] = seq
        self.frames_sent += len(arr)
        self.messages_sent += sent
        return sent

    def wait_for_subscriber(self, timeout: float = 5.0) -> bool:
        """Block until a subscription message arrives (True) or ``timeout`` s pass (False)."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not self._sock.poll(int(left * 1000) + 1, zmq.POLLIN):
                return False
            msg = self._sock.recv()
            if msg[:1] == b"\x01":
                self.subscriptions += 1
                return True

    def wait_for_refusals(self, count: int = 1, timeout: float = 5.0,
                          reason: str | Iterable[str] | None = None) -> bool:
        """Block until ``count`` handshakes were refused (of ``reason``, e.g.
        ``"unlisted-key"``, ``"no-key"``, ``"address"``, or any of several), True, or
        ``timeout`` s pass."""
        if self.security is None:
            raise ValueError("this publisher refuses nobody: it has no curve_secret or allow")
        reasons = None if reason is None else (
            (reason,) if isinstance(reason, str) else tuple(reason))

        def enough(s: dict) -> bool:
            by = s["refused_by_reason"]
            n = s["refused"] if reasons is None else sum(by.get(r, 0) for r in reasons)
            return n >= count

        return self.security.wait(enough, timeout)

    def stats(self) -> dict:
        out = {
            "endpoint": self.endpoint,
            "frames_sent": self.frames_sent,
            "messages_sent": self.messages_sent,
            "sndhwm": self.hwm,
        }
        if self.security is not None:
            out.update(self.security.stats())
        return out

    def _close_now(self) -> None:
        self._closed = True
        self._shut(0)

    def _shut(self, linger_ms: int) -> None:
        # watcher first (it owns the monitor), then the socket (its listener stops at once, so
        # no client connects after the ZAP handler is gone), then the handler, then the context
        if self.security is not None:
            self.security.stop_watching(self._sock)
        self._sock.close(linger_ms)
        if self.security is not None:
            self.security.stop_zap()
        if self._own_ctx:
            if self.security is not None and self.security.threads_alive():
                # a security thread stuck outside ZeroMQ would hold term() for as long: let
                # the context end in the background rather than hang the caller
                log.error("ZeroMQ publisher: a security thread did not stop; its context is "
                          "closed in the background")
                threading.Thread(target=self._ctx.term, name="mocapstream-zmq-term",
                                 daemon=True).start()
            else:
                self._ctx.term()  # waits for the linger: queued messages still go out

    def close(self, linger_ms: int | None = None) -> None:
        if not self._closed:
            self._closed = True
            self._shut(DEFAULT_LINGER_MS if linger_ms is None else linger_ms)

    def __enter__(self) -> Publisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    async def __aenter__(self) -> Publisher:
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()


__all__ = ["DEFAULT_HWM", "DEFAULT_URL", "Publisher"]

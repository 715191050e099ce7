"""Serve scene messages live to Foxglove / Lichtblick through the Foxglove SDK's WebSocket server.

``LiveServer`` owns one SDK ``Context`` and the server bound to it. Channels are made per avatar
when its first messages are logged (or ahead, ``add_avatar``): a connected viewer receives an
``advertise`` for ``/avatar/<i>/tf`` and ``/avatar/<i>/skeleton`` as each performer appears.

Nothing here waits for a viewer. ``Channel.log`` hands the bytes to the SDK, whose server queues
at most ``backlog`` data messages per client (``message_backlog_size``) and drops that client's
oldest one when its queue is full; a client whose control queue (the same size) fills is
disconnected. So a slow viewer loses its own oldest messages, and the caller never blocks.
``viewed(avatar)`` says whether any client subscribes to that avatar's channels, so the caller
can skip encoding what nobody watches.

The SDK is imported where a server starts (``errors.require_extra``); this module knows nothing of
receivers (it sits below them: the caller hands it ``SceneMessages``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from ..errors import require_extra
from .foxglove import MESSAGE_ENCODING, SCENE_SCHEMA, TF_SCHEMA, skeleton_topic, tf_topic

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
#: Messages the SDK queues per client before dropping that client's oldest (its own default):
#: two messages a frame, so 512 frames, 2 s of one performer at 240 Hz.
DEFAULT_BACKLOG = 1024
LOOPBACK = ("127.0.0.1", "localhost", "::1")


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` keeps the server on this machine."""
    return host in LOOPBACK or host.startswith("127.")


class _Listener:
    """The SDK's server listener: counts subscriptions and reports them (called from the SDK's
    threads; ``on_event`` must not block)."""

    def __init__(self, on_event: Callable[[str], Any] | None) -> None:
        self._on_event = on_event
        self._lock = threading.Lock()
        self.subscriptions: set[tuple[int, int]] = set()
        self.clients: set[int] = set()
        self.subscribed_total = 0

    def _say(self, text: str) -> None:
        if self._on_event is not None:
            self._on_event(text)

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self.subscriptions.add((client.id, channel.id))
            self.clients.add(client.id)
            self.subscribed_total += 1
        self._say(f"viewer {client.id} subscribed to {channel.topic}")

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self.subscriptions.discard((client.id, channel.id))
            if not any(c == client.id for c, _ in self.subscriptions):
                self.clients.discard(client.id)
        self._say(f"viewer {client.id} unsubscribed from {channel.topic}")


class LiveServer:
    """A Foxglove WebSocket server for ``SceneMessages`` (``scene.foxglove.SceneEncoder``).

    ``host`` / ``port`` as the SDK binds them (port 0: a free one, see ``port``); ``backlog``
    messages per client (the SDK's drop-oldest queue); ``on_event(text)`` hears about channels
    made and viewers subscribing (from any thread; it must not block). Close it (or use ``with``)
    to stop the server.
    """

    def __init__(
        self,
        *,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        name: str = "mocapstream",
        backlog: int = DEFAULT_BACKLOG,
        on_event: Callable[[str], Any] | None = None,
        feature: str = "the Foxglove live server",
    ) -> None:
        fox = require_extra("foxglove", "foxglove", feature)
        from .schemas import schema_data

        self._fox = fox
        self._context = fox.Context()
        self._schemas = {
            name_: fox.Schema(name=name_, encoding="protobuf", data=schema_data(name_))
            for name_ in (TF_SCHEMA, SCENE_SCHEMA)
        }
        self._on_event = on_event
        self._listener = _Listener(on_event)
        self._lock = threading.Lock()  # channels may be made from a worker and read for stats
        self._channels: dict[int, tuple[Any, Any]] = {}
        self.frames_published = 0
        self.messages_published = 0
        self.host = host
        self._server = fox.start_server(
            host=host,
            port=port,
            name=name,
            context=self._context,
            message_backlog_size=int(backlog),
            server_listener=self._listener,
        )
        self.backlog = int(backlog)
        self._closed = False

    @property
    def port(self) -> int:
        """The port the server listens on (the real one when 0 was asked)."""
        return int(self._server.port)

    @property
    def url(self) -> str:
        """The address a viewer on this machine connects to (``ws://localhost:PORT`` for
        loopback and every-interface binds; otherwise the bound host)."""
        host = self.host
        if host in ("0.0.0.0", "::", "") or is_loopback(host):
            host = "localhost"
        elif ":" in host:
            host = f"[{host}]"
        return f"ws://{host}:{self.port}"

    def __contains__(self, avatar: object) -> bool:
        return avatar in self._channels

    def add_avatar(self, avatar: int) -> list[str]:
        """Make (and advertise) ``avatar``'s two channels; the topics made (none if they were
        there)."""
        avatar = int(avatar)
        with self._lock:
            if avatar in self._channels or self._closed:
                return []
            fox, ctx = self._fox, self._context
            tf = fox.Channel(tf_topic(avatar), schema=self._schemas[TF_SCHEMA],
                             message_encoding=MESSAGE_ENCODING, context=ctx)
            skel = fox.Channel(skeleton_topic(avatar), schema=self._schemas[SCENE_SCHEMA],
                               message_encoding=MESSAGE_ENCODING, context=ctx)
            self._channels[avatar] = (tf, skel)
        topics = [tf_topic(avatar), skeleton_topic(avatar)]
        if self._on_event is not None:
            self._on_event(f"serving {topics[0]} ({TF_SCHEMA}), {topics[1]} ({SCENE_SCHEMA})")
        return topics

    def viewed(self, avatar: int) -> bool:
        """Whether some client subscribes to one of ``avatar``'s channels (False before they
        exist)."""
        pair = self._channels.get(int(avatar))
        return pair is not None and (pair[0].has_sinks() or pair[1].has_sinks())

    def log(self, msgs: Any) -> None:
        """Log ``msgs`` (``SceneMessages``): each frame's FrameTransforms and SceneUpdate on its
        avatar's channels, at its ``log_time_ns``. Channels of a new avatar are made first."""
        avatars = msgs.avatar.tolist()
        times = msgs.log_time_ns.tolist()
        channels = self._channels
        for avatar, t, tf, skel in zip(avatars, times, msgs.tf, msgs.skeleton, strict=True):
            pair = channels.get(avatar)
            if pair is None:
                self.add_avatar(avatar)
                pair = channels[avatar]
            pair[0].log(tf, log_time=t)
            pair[1].log(skel, log_time=t)
        self.frames_published += len(avatars)
        self.messages_published += 2 * len(avatars)

    def stats(self) -> dict:
        """What the server did: frames and messages logged, channels, viewers."""
        listener = self._listener
        with listener._lock:
            viewers = len(listener.clients)
            subscriptions = len(listener.subscriptions)
        return {
            "url": self.url,
            "avatars": len(self._channels),
            "frames_published": self.frames_published,
            "messages_published": self.messages_published,
            "viewers": viewers,
            "subscriptions": subscriptions,
            "subscribed_total": listener.subscribed_total,
            "backlog": self.backlog,
        }

    def close(self) -> None:
        """Stop the server (clients are disconnected) and close the channels."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            pairs = list(self._channels.values())
        self._server.stop()
        for pair in pairs:
            for channel in pair:
                channel.close()

    def __enter__(self) -> LiveServer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


__all__ = ["DEFAULT_BACKLOG", "DEFAULT_HOST", "DEFAULT_PORT", "LiveServer", "is_loopback"]

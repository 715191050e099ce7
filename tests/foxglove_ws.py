"""A small Foxglove WebSocket protocol client for tests and benchmarks (``websockets`` +
``google.protobuf``), independent of the SDK that serves: it speaks the protocol from its
specification and decodes the messages with the schemas the server advertises.

The protocol as the SDK's server speaks it: subprotocol ``foxglove.sdk.v1`` (the SDK refuses a
client offering only the older name ``foxglove.websocket.v1``); JSON text messages ``serverInfo``,
``advertise`` (channels: id, topic, encoding, schemaName, schema, schemaEncoding; a protobuf
schema is a base64 FileDescriptorSet), ``unadvertise``; the client's ``subscribe``; binary
``messageData``: opcode 0x01, u32 subscription id, u64 log time ns, payload (little endian).
"""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

SUBPROTOCOL = "foxglove.sdk.v1"
OLD_SUBPROTOCOL = "foxglove.websocket.v1"
MESSAGE_DATA = 0x01
_HEADER = struct.Struct("<BIQ")


def message_class(schema_name: str, fds_bytes: bytes) -> Any:
    """The protobuf message class of ``schema_name`` from a FileDescriptorSet."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(fds_bytes)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


@dataclass
class Message:
    topic: str
    log_time_ns: int
    data: bytes
    received_ns: int  # this client's monotonic clock when it read the message

    def decode(self, client: FoxgloveClient) -> Any:
        return client.decode(self)


@dataclass
class FoxgloveClient:
    """Connect with ``await FoxgloveClient.connect(url)``; ``auto_subscribe`` subscribes to every
    channel as it is advertised. State changes wake ``wait_until``."""

    ws: Any
    auto_subscribe: bool = False
    server_info: dict | None = None
    channels: dict[int, dict] = field(default_factory=dict)
    subscriptions: dict[int, int] = field(default_factory=dict)  # subscription id -> channel id
    messages: list[Message] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)  # topic -> messages
    keep: bool = True  # False: count messages only (a benchmark's viewer)
    unadvertised: list[int] = field(default_factory=list)
    statuses: list[dict] = field(default_factory=list)  # the server's status messages
    resubscribed: int = 0  # subscriptions sent again after an "Unknown channel ID"
    _changed: asyncio.Condition = field(default_factory=asyncio.Condition)
    _classes: dict[int, Any] = field(default_factory=dict)
    _next_sub: int = 1
    _task: asyncio.Task | None = None
    closed: bool = False

    @classmethod
    async def connect(cls, url: str, *, auto_subscribe: bool = False, keep: bool = True,
                      subprotocol: str = SUBPROTOCOL, **kwargs: Any) -> FoxgloveClient:
        import websockets

        ws = await websockets.connect(url, subprotocols=[subprotocol], max_size=None,
                                      **kwargs)
        client = cls(ws, auto_subscribe=auto_subscribe, keep=keep)
        client._task = asyncio.ensure_future(client._read())
        return client

    async def _read(self) -> None:
        try:
            async for raw in self.ws:
                if isinstance(raw, (bytes, bytearray)):
                    self._binary(bytes(raw))
                    async with self._changed:
                        self._changed.notify_all()
                    continue
                msg = json.loads(raw)
                op = msg.get("op")
                if op == "serverInfo":
                    self.server_info = msg
                elif op == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        self.channels[ch["id"]] = ch
                        new.append(ch["id"])
                    if self.auto_subscribe:
                        await self.subscribe(new)
                elif op == "status":
                    self.statuses.append(msg)
                    await self._resubscribe(msg.get("message", ""))
                elif op == "unadvertise":
                    for cid in msg["channelIds"]:
                        self.channels.pop(cid, None)
                        self.unadvertised.append(cid)
                async with self._changed:
                    self._changed.notify_all()
        except Exception:  # the connection closed: waiters see ``closed``
            pass
        finally:
            self.closed = True
            async with self._changed:
                self._changed.notify_all()

    def _binary(self, raw: bytes) -> None:
        if raw[0] != MESSAGE_DATA:
            return
        _, sub_id, log_time = _HEADER.unpack_from(raw, 0)
        cid = self.subscriptions.get(sub_id)
        topic = self.channels[cid]["topic"] if cid in self.channels else f"?{sub_id}"
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if self.keep:
            self.messages.append(Message(topic, log_time, raw[_HEADER.size:],
                                         time.monotonic_ns()))

    async def _resubscribe(self, text: str) -> None:
        """The SDK (0.30) can refuse a subscription to a channel it has just advertised
        ("Unknown channel ID: N": its advertise goes out before the channel is in the client's
        table); a subscription so refused is sent again, as a viewer would on a retry."""
        prefix = "Unknown channel ID: "
        if not text.startswith(prefix) or not text[len(prefix):].isdigit():
            return
        cid = int(text[len(prefix):])
        subs = [{"id": sid, "channelId": c} for sid, c in self.subscriptions.items() if c == cid]
        if subs and cid in self.channels:
            self.resubscribed += 1
            await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def subscribe(self, channel_ids: list[int]) -> list[int]:
        """Subscribe to these channels; the subscription ids."""
        subs = []
        for cid in channel_ids:
            sid = self._next_sub
            self._next_sub += 1
            self.subscriptions[sid] = cid
            subs.append({"id": sid, "channelId": cid})
        if subs:
            await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        return [s["id"] for s in subs]

    def channel(self, topic: str) -> dict | None:
        return next((c for c in self.channels.values() if c["topic"] == topic), None)

    def topics(self) -> set[str]:
        return {c["topic"] for c in self.channels.values()}

    def decode(self, message: Message) -> Any:
        ch = self.channel(message.topic)
        assert ch is not None, f"no channel {message.topic}"
        cls = self._classes.get(ch["id"])
        if cls is None:
            assert ch["encoding"] == "protobuf" and ch["schemaEncoding"] == "protobuf", ch
            cls = self._classes[ch["id"]] = message_class(ch["schemaName"],
                                                          base64.b64decode(ch["schema"]))
        return cls.FromString(message.data)

    def of(self, topic: str) -> list[Message]:
        return [m for m in self.messages if m.topic == topic]

    async def wait_until(self, predicate: Callable[[], bool], timeout: float) -> None:
        """Until ``predicate()`` holds (checked on every message); TimeoutError after
        ``timeout`` s, AssertionError if the connection closes first."""

        async def wait() -> None:
            async with self._changed:
                while not predicate():
                    assert not self.closed, "the server closed the connection"
                    await self._changed.wait()

        try:
            await asyncio.wait_for(wait(), timeout)
        except asyncio.TimeoutError:
            raise TimeoutError(f"not within {timeout} s; topics {sorted(self.topics())}, "
                               f"messages {self.counts}") from None

    async def close(self) -> None:
        await self.ws.close()
        if self._task is not None:
            await self._task


__all__ = ["OLD_SUBPROTOCOL", "SUBPROTOCOL", "FoxgloveClient", "Message", "message_class"]

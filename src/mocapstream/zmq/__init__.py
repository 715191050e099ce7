"""Fan-out of frame records to other processes over ZeroMQ (PUB/SUB, msgpack envelope).

>>> pub = Publisher("tcp://127.0.0.1:7020")            # doctest: +SKIP
>>> pub.publish(frames, name="Alice")                   # doctest: +SKIP
>>> async for frame in subscribe("tcp://127.0.0.1:7020"):  # doctest: +SKIP
...     print(frame["frame"], subscription.stats()["gaps"])
"""

from __future__ import annotations

from .envelope import (
    FORMAT_VERSION,
    MAX_FRAMES_PER_MESSAGE,
    Envelope,
    EnvelopeVersionError,
    MalformedEnvelope,
    pack,
    topic,
    unpack,
)
from .gaps import GapCounter
from .keys import KeyFileError, generate_keys
from .publisher import DEFAULT_HWM, DEFAULT_URL, Publisher
from .subscriber import BlockingSubscription, Subscription, subscribe, subscribe_blocking

__all__ = [
    "DEFAULT_HWM",
    "DEFAULT_URL",
    "FORMAT_VERSION",
    "MAX_FRAMES_PER_MESSAGE",
    "BlockingSubscription",
    "Envelope",
    "EnvelopeVersionError",
    "GapCounter",
    "KeyFileError",
    "MalformedEnvelope",
    "Publisher",
    "Subscription",
    "generate_keys",
    "pack",
    "subscribe",
    "subscribe_blocking",
    "topic",
    "unpack",
]

"""Live reception: asyncio UDP / TCP transports, a ring per avatar, subscribers, honest stats.

``Receiver`` is the entry point; see its docstring and the README's "Receiving live" section.
"""

from __future__ import annotations

from .control import CommandError, CommandFailed, CommandTimeout, NoCommandChannel
from .loop import run
from .receiver import DEFAULT_MAX_AVATARS, Receiver
from .ring import FrameRing
from .stats import FrameNumbers
from .subscription import POLICIES, SubscriberOverrun, Subscription

__all__ = [
    "DEFAULT_MAX_AVATARS",
    "POLICIES",
    "CommandError",
    "CommandFailed",
    "CommandTimeout",
    "FrameNumbers",
    "FrameRing",
    "NoCommandChannel",
    "Receiver",
    "SubscriberOverrun",
    "Subscription",
    "run",
]

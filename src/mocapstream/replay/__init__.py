"""The replay server: stream recorded captures as Axis Studio would, so everything runs without
a suit. ``ReplayServer`` (asyncio context manager, the sender), ``FaultConfig`` (seeded fault
injection) and ``ReplayTicks`` (the pure core: numbered, faulted packet ticks, no I/O).
"""

from __future__ import annotations

from .faults import FAULT_KINDS, FaultConfig
from .server import ReplayError, ReplayServer
from .sources import DEFAULT_RATE_HZ, CaptureError
from .ticks import ReplayTicks, Tick, replay_ticks

__all__ = ["DEFAULT_RATE_HZ", "FAULT_KINDS", "CaptureError", "FaultConfig", "ReplayError",
           "ReplayServer", "ReplayTicks", "Tick", "replay_ticks"]

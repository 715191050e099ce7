"""The replay server: stream recorded captures as Axis Studio would, so everything runs without
a suit. ``ReplayServer`` (asyncio context manager) and ``FaultConfig`` (seeded fault injection).
"""

from __future__ import annotations

from .faults import FAULT_KINDS, FaultConfig
from .server import ReplayError, ReplayServer
from .sources import DEFAULT_RATE_HZ, CaptureError

__all__ = ["DEFAULT_RATE_HZ", "FAULT_KINDS", "CaptureError", "FaultConfig", "ReplayError",
           "ReplayServer"]

"""Event loop selection: uvloop when installed, plain asyncio otherwise (or when asked).

The receiver works on both; uvloop only makes every wake-up cheaper. ``MOCAPSTREAM_LOOP=asyncio``
in the environment forces the stock loop (for comparisons and for debugging).
"""

from __future__ import annotations

import asyncio
import os
import sys
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

T = TypeVar("T")


def uvloop_available() -> bool:
    try:
        import uvloop  # noqa: F401
    except ImportError:
        return False
    return True


def wants_uvloop(use_uvloop: bool | None = None) -> bool:
    if use_uvloop is None:
        use_uvloop = os.environ.get("MOCAPSTREAM_LOOP", "").lower() not in ("asyncio", "stock")
    return bool(use_uvloop) and uvloop_available()


def loop_factory(use_uvloop: bool | None = None) -> Callable[[], asyncio.AbstractEventLoop]:
    if wants_uvloop(use_uvloop):
        import uvloop

        return uvloop.new_event_loop
    return asyncio.new_event_loop


def run(main: Coroutine[Any, Any, T], *, use_uvloop: bool | None = None) -> T:
    """``asyncio.run(main)`` on uvloop when available."""
    factory = loop_factory(use_uvloop)
    if sys.version_info >= (3, 11):
        with asyncio.Runner(loop_factory=factory) as runner:
            return runner.run(main)
    loop = factory()  # pragma: no cover - Python 3.10
    try:
        asyncio.set_event_loop(loop)
        return loop.run_until_complete(main)
    finally:
        asyncio.set_event_loop(None)
        loop.close()


def loop_name(loop: asyncio.AbstractEventLoop | None = None) -> str:
    loop = loop or asyncio.get_running_loop()
    module = type(loop).__module__.split(".")[0]
    return "uvloop" if module == "uvloop" else "asyncio"


__all__ = ["loop_factory", "loop_name", "run", "uvloop_available", "wants_uvloop"]

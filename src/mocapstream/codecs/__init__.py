"""Sans-IO wire codecs: pure functions and small state machines from bytes to records and back.

``FORMATS[name]`` is each format's ``Codec`` (``codecs.registry``): its start token, record
dtype, options and uniform ``decode`` / ``decode_into`` / ``encode`` entry points. One module
per format (``calc``, ``calc_legacy``, ``bvh``, ``bvh_string``); ``Framer`` cuts byte streams
into frames. No sockets, no asyncio, no clocks in here.
"""

from __future__ import annotations

from .errors import *  # noqa: F403
from .errors import __all__ as _errors_all
from .registry import FORMATS, Codec


def __getattr__(name: str):
    import importlib

    if name == "Framer":
        from .framer import Framer

        return Framer
    if name in {c.module_name for c in FORMATS.values()}:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["FORMATS", "Codec", "Framer", *_errors_all]  # noqa: F405

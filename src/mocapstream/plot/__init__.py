"""Plots of a capture (docs/PLOT.md), drawn with matplotlib, imported when a figure is made.

``mocapstream.plot.capture(path, ...)`` is the figure of ``mocapstream plot``; ``plot.bins``
holds the bounded-memory reductions it is drawn from (numpy only). Importing this package does
not import matplotlib.
"""

from __future__ import annotations

import importlib
from typing import Any

# public name -> module that defines it (loaded on first use)
_LAZY = {
    "capture": "mocapstream.plot.api",
    "PlotError": "mocapstream.plot.api",
    "PANELS": "mocapstream.plot.api",
    "DEFAULT_JOINTS": "mocapstream.plot.api",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


__all__ = list(_LAZY)

"""Receive, record and replay Noitom Perception Neuron motion-capture streams.

The light, always-needed names (the record and the skeletons) import eagerly; the rest load on
first use so that ``import mocapstream`` stays cheap for processes that only subscribe.
"""

from __future__ import annotations

import importlib
from typing import Any

from . import skeleton
from .errors import CsvFormatError, DecodeError, MocapstreamError
from .record import FRAME_DTYPE, LOST_UNKNOWN, empty_frames, lost_rate, segment

__version__ = "0.1.0"

# public name -> module that defines it
_LAZY = {
    "open_capture": "mocapstream.capture.open",
    "create_capture": "mocapstream.capture.open",
    "convert": "mocapstream.capture.convert",
    "to_dataframe": "mocapstream.capture.dataframe",
    "from_dataframe": "mocapstream.capture.dataframe",
    "CaptureError": "mocapstream.capture.kinds",
    "read_csv": "mocapstream.capture.csv",
    "write_csv": "mocapstream.capture.csv",
    "CsvWriter": "mocapstream.capture.csv",
    "CsvReader": "mocapstream.capture.csv",
    "csv_info": "mocapstream.capture.csv",
    "read_mcap": "mocapstream.capture.mcap",
    "write_bvh": "mocapstream.capture.bvh_writer",
    "McapWriter": "mocapstream.capture.mcap",
    "Receiver": "mocapstream.live",
    "Subscription": "mocapstream.live",
    "SubscriberOverrun": "mocapstream.live",
    "ReplayServer": "mocapstream.replay",
    "codecs": "mocapstream.codecs",
    "synth": "mocapstream.synth",
    "zmq": "mocapstream.zmq",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'mocapstream' has no attribute {name!r}")
    mod = importlib.import_module(module)
    value = mod if module == f"mocapstream.{name}" else getattr(mod, name)
    globals()[name] = value
    return value


__all__ = [
    "FRAME_DTYPE",
    "LOST_UNKNOWN",
    "CsvFormatError",
    "DecodeError",
    "MocapstreamError",
    "__version__",
    "empty_frames",
    "lost_rate",
    "segment",
    "skeleton",
    *_LAZY,
]

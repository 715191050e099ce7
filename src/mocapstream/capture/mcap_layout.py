"""How a capture lays its frames out in MCAP: names, the schema, one frame per Message record,
and the errors a reader raises. Shared by the writer and the reader (``capture.mcap`` says the
layout in words)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import MocapstreamError
from ..record import FRAME_DTYPE
from .mcap_records import MESSAGE_HEAD, RECORD_HEAD

#: Version of our schema's layout; a reader refuses newer versions by name.
MCAP_FORMAT_VERSION = 1
SCHEMA_NAME = "mocapstream.Frame"
SCHEMA_ENCODING = "mocapstream.numpy-dtype"
MESSAGE_ENCODING = "mocapstream.frame"
SESSION_METADATA = "mocapstream.session"
SUMMARY_METADATA = "mocapstream.summary"

ITEMSIZE = FRAME_DTYPE.itemsize
#: Bytes of a Message record before its data, and of a whole Message record holding one frame.
MESSAGE_PREFIX = RECORD_HEAD.size + MESSAGE_HEAD.size
MESSAGE_RECORD_SIZE = MESSAGE_PREFIX + ITEMSIZE
#: One frame's raw bytes.
RAW = np.dtype((np.void, ITEMSIZE))
#: A Message record holding one frame, field by field (the spec's layout, little-endian).
MESSAGE_RECORD = np.dtype({
    "names": ["opcode", "length", "channel", "sequence", "log_time", "publish_time", "data"],
    "formats": ["u1", "<u8", "<u2", "<u4", "<u8", "<u8", RAW],
    "offsets": [0, 1, 9, 11, 15, 23, MESSAGE_PREFIX],
    "itemsize": MESSAGE_RECORD_SIZE,
})


class McapFormatError(MocapstreamError, ValueError):
    """An MCAP file whose frames we cannot read (bad magic, newer schema, bad size) or that is
    damaged (a chunk or section whose CRC does not match, a chunk that does not decode);
    ``offset`` is the byte offset of the damaged record when known."""

    def __init__(
        self, message: str, offset: int | None = None, *, skippable: bool = False
    ) -> None:
        super().__init__(message)
        self.offset = offset
        #: ``skip_damaged=True`` (``--skip-damaged``) would read on past this damage.
        self.skippable = skippable


class McapNotClosed(MocapstreamError):
    """The file ends without a footer: the recorder was killed or the file is still open."""


class McapNotClosedWarning(UserWarning):
    """Same as ``McapNotClosed``, as a warning: every whole message was still read."""


def schema_data() -> bytes:
    """Our schema's data: JSON naming the record's numpy dtype, so that any tool can decode it."""
    return json.dumps(
        {
            "format": "mocapstream.frame",
            "version": MCAP_FORMAT_VERSION,
            "byteorder": "little",
            "itemsize": ITEMSIZE,
            "descr": np.lib.format.dtype_to_descr(FRAME_DTYPE),
        },
        separators=(",", ":"),
    ).encode()


def avatar_topic(avatar: int) -> str:
    return f"/avatar/{int(avatar)}"


def is_our_schema(name: str, encoding: str, data: bytes, path: Path) -> bool:
    """Whether a schema is ours; ours in a version or size we cannot read raises."""
    if name != SCHEMA_NAME or encoding != SCHEMA_ENCODING:
        return False
    try:
        spec = json.loads(data)
        version = int(spec["version"])
        itemsize = int(spec["itemsize"])
    except (ValueError, KeyError, TypeError):
        raise McapFormatError(f"{path}: schema {SCHEMA_NAME} has unreadable data") from None
    if version != MCAP_FORMAT_VERSION:
        raise McapFormatError(
            f"{path}: capture format version {version} is not supported: this mocapstream "
            f"reads version {MCAP_FORMAT_VERSION}"
        )
    if itemsize != ITEMSIZE or spec.get("byteorder", "little") != "little":
        raise McapFormatError(f"{path}: records of {itemsize} bytes, expected {ITEMSIZE}")
    return True


def version_text() -> str:
    try:
        from .. import __version__
    except ImportError:  # pragma: no cover
        __version__ = "unknown"
    return f"mocapstream {__version__}"

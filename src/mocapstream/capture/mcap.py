"""Lossless captures in MCAP (https://mcap.dev), the container rosbag2 and Foxglove use.

Layout, so that any MCAP tool can list and read a capture:

- one channel per avatar, topic ``/avatar/<index>``, message encoding ``MESSAGE_ENCODING``,
  channel metadata ``{"avatar": "<index>", "name": "<avatar name>"}``;
- one schema, name ``SCHEMA_NAME``, encoding ``SCHEMA_ENCODING`` (a custom encoding: the messages
  are neither JSON nor protobuf, so claiming a well-known one would mislead decoders). Its data is
  JSON: ``{"format": "mocapstream.frame", "version": 1, "byteorder": "little", "itemsize": 4808,
  "descr": <numpy array-protocol descr of FRAME_DTYPE>}``;
- each message is one frame's ``FRAME_DTYPE`` record as its raw 4808 bytes, log time and
  publish time = the receive wall time (ns since the Unix epoch; when a frame has none, see
  ``McapWriter``), sequence = frame number mod 2**32;
- a metadata record ``mocapstream.session`` (source address, wire format, skeleton, software
  version, ...) written first, and ``mocapstream.summary`` (frames per avatar, loss counters)
  written on close;
- the schema, channel and metadata records outside chunks; a summary section (schemas,
  channels, statistics, chunk and metadata indexes, summary offsets) and footer on close;
- optionally other channels of any schema in the same chunks (``McapWriter.add_channel`` /
  ``write_messages``): ``foxglove=True`` adds per avatar ``/avatar/<i>/tf`` and
  ``/avatar/<i>/skeleton`` (``capture.mcap_scene``). Readers of frames skip them.

Chunks and crash safety: ``McapWriter.flush()`` - which the recorder calls at least every flush
interval - closes the chunk in progress (with its CRC and message indexes) and hands it to the
OS, so a SIGKILL keeps every chunk up to the last flush (a chunk also closes once it holds more
than ``CHUNK_SIZE``, 1 MiB). Chunks are compressed with ``compression`` (``none``, the default;
``zstd`` or ``lz4``), also written in the session metadata. A file cut short has no summary or
footer: ``read_mcap`` streams every whole chunk and message before the cut and then reports that
the file was not closed (``McapNotClosedWarning``, or ``McapNotClosed`` with ``strict=True``).

Integrity checks on read (any MCAP file): each chunk's uncompressed CRC (when not 0), its size
and that it decompresses and parses; the data-section CRC in the DataEnd record and the summary
CRC in the footer (when not 0); a record of a closed file that runs past its end. A failure
raises ``McapFormatError`` naming the byte offset of the chunk / record (``.offset``). With
``skip_damaged=True`` damaged chunks are skipped instead and listed in ``McapCapture.damage``
(offset, reason, and the frames lost, from the message index records after the chunk);
``damage_text()`` says it in words. The data-section CRC covers records outside chunks too
(metadata, unchunked messages), so for an unchunked file a mismatch is only known at the end,
after its frames were read. Schemas and channels come from the summary section when the file is
closed, so a damaged chunk that held a channel's definition costs only its own frames.

Why the format is owned here rather than left to the ``mcap`` package: its public API cannot
keep this module's behaviour, nor its speed. Measured on a 100,000-frame capture (mcap 1.6.0):

- a file cut short: ``make_reader(...).iter_messages()`` raises (it seeks the footer first) and
  yields nothing; ``StreamReader`` yields what precedes the cut but reports no byte offsets;
- a damaged chunk: ``StreamReader(validate_crcs=True)`` raises ``CRCValidationError`` and its
  generator is finished, so nothing after the chunk can be read (no ``skip_damaged``); the
  summary CRC is never checked;
- reading: ``make_reader().iter_messages()`` builds a Python object per message, 84,000
  frames/s against this reader's 207,000 (uncompressed, frames into ``FRAME_DTYPE`` batches);
- writing: ``Writer.add_message`` per frame (chunked, CRCs) 61,000 frames/s; building each
  batch's Message records with numpy, as ``McapWriter`` does, 135,000 in the same run (a chunk
  per 240 frames, uncompressed; ``tools/bench_fanout.py --only recording``).

So the writer and the reader are ours, in ``mcap_records`` (the container's bytes),
``mcap_layout`` (our schema and channels), ``mcap_writer`` and ``mcap_reader``; the ``mcap``
package is the independent check in the tests: every kind of file we write is read back by its
readers with CRC validation, and our reader reads files its ``Writer`` writes.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

from ..skeleton import N_SEGMENTS
from .mcap_layout import (
    MCAP_FORMAT_VERSION,
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    SCHEMA_NAME,
    SESSION_METADATA,
    SUMMARY_METADATA,
    McapFormatError,
    McapNotClosed,
    McapNotClosedWarning,
    avatar_topic,
    schema_data,
)
from .mcap_reader import (
    ChannelInfo,
    Damage,
    McapCapture,
    mcap_frame_counts,
    open_mcap,
    read_mcap,
)
from .mcap_records import COMPRESSIONS, MAGIC
from .mcap_writer import CHUNK_SIZE, DEFAULT_COMPRESSION, McapWriter


def mcap_info(path: str | os.PathLike[str]) -> dict:
    """Frames per avatar, session metadata, closed state and integrity, from one pass over the
    file. Damaged chunks are skipped and listed under ``damaged`` (nothing raises for them).
    ``rate_hz`` per avatar: what replay takes from the receive times (``capture.rate.
    infer_rate`` over the avatar's first ``RATE_SAMPLE`` frames), None without them.
    ``channels``: messages per topic, every channel; ``other_channels``: the ones that hold no
    frames (e.g. the Foxglove scene), with their schema's name."""
    from .rate import RATE_SAMPLE, infer_rate

    cap = open_mcap(path)
    frames: dict[int, int] = {}
    samples: dict[int, list[np.ndarray]] = {}
    first = last = None
    posi_seen = np.zeros(N_SEGMENTS, dtype=bool)  # segments with a joint position somewhere
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", McapNotClosedWarning)
        for batch in cap.batches(4096, skip_damaged=True):
            posi_seen |= np.isfinite(batch["joint_posi"]).all(axis=2).any(axis=0)
            for a, c in zip(*np.unique(batch["avatar"], return_counts=True), strict=True):
                n = frames.get(int(a), 0)
                if n < RATE_SAMPLE:
                    samples.setdefault(int(a), []).append(batch[batch["avatar"] == a])
                frames[int(a)] = n + int(c)
            walls = batch["recv_wall_ns"]
            if first is None:
                first = int(walls[0])
            last = int(walls[-1])
    return {
        "path": str(cap.path),
        "frames": sum(frames.values()),
        "per_avatar": {str(a): n for a, n in sorted(frames.items())},
        "rate_hz": {
            str(a): infer_rate(np.concatenate(samples[a])[:RATE_SAMPLE]) for a in sorted(samples)
        },
        "channels": {c.topic: c.messages for c in cap.channels.values()},
        "other_channels": {c.topic: {"schema": c.schema, "messages": c.messages}
                           for c in cap.channels.values() if not c.ours},
        "closed": cap.closed,
        "session": cap.session,
        "summary": cap.metadata.get(SUMMARY_METADATA, {}),
        "duration_s": (last - first) / 1e9 if first and last else None,
        "joint_posi_segments": int(posi_seen.sum()) if frames else None,
        "integrity": {
            "chunks": cap.chunks,
            "chunks_with_crc": cap.chunks_with_crc,
            "compression": sorted(cap.compressions),
            "data_crc": cap.data_crc,
            "summary_crc": cap.summary_crc,
        },
        "damaged": cap.damage_summary() if cap.damage or cap.orphan_messages else None,
    }


__all__ = [
    "CHUNK_SIZE",
    "COMPRESSIONS",
    "DEFAULT_COMPRESSION",
    "MAGIC",
    "MCAP_FORMAT_VERSION",
    "MESSAGE_ENCODING",
    "SCHEMA_ENCODING",
    "SCHEMA_NAME",
    "SESSION_METADATA",
    "SUMMARY_METADATA",
    "ChannelInfo",
    "Damage",
    "McapCapture",
    "McapFormatError",
    "McapNotClosed",
    "McapNotClosedWarning",
    "McapWriter",
    "avatar_topic",
    "mcap_frame_counts",
    "mcap_info",
    "open_mcap",
    "read_mcap",
    "schema_data",
]

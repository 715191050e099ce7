"""A capture reader in a child process, so that parsing never holds the sender's GIL.

Parsing a CSV batch holds the GIL for up to ~10 ms here (numpy's text parser), longer than a
240 Hz frame period; in a thread of the sending process that delays sends. In a child process
it runs on another core and the parent only copies raw records out of a pipe (the wait
releases the GIL).

Protocol on the child's stdout, one message each: a kind byte, a u32 little-endian length,
the payload. ``B``: a batch of FRAME_DTYPE records (raw bytes); ``E``: the end of a pass over
the file; ``X``: an error (JSON: type, message), after which the child exits. On stdin the
parent writes ``A`` for another pass; end of file (the parent closing) ends the child.

Run as ``python -m mocapstream.replay.reader_child KIND PATH BATCH`` (KIND ``csv`` / ``mcap``).
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import CsvFormatError, MocapstreamError
from ..record import FRAME_DTYPE

_HEAD = struct.Struct("<cI")


def _batches(kind: str, path: str, batch: int) -> Iterator[np.ndarray]:
    """A pass over the capture, opened as the kinds table's ``kind`` (a recording cut by a
    killed recorder replays up to its last whole row or chunk, with a warning)."""
    from ..capture.open import open_capture

    return open_capture(path, kind=kind).frames(batch)


def _child(kind: str, path: str, batch: int) -> int:
    import signal

    # Ctrl-C reaches the whole process group: the parent decides when this child ends (by
    # closing its pipes), so that a user's stop never looks like a reader failure.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    out = sys.stdout.buffer
    try:
        while True:
            try:
                for frames in _batches(kind, path, batch):
                    data = np.ascontiguousarray(frames, dtype=FRAME_DTYPE).tobytes()
                    out.write(_HEAD.pack(b"B", len(data)))
                    out.write(data)
                    out.flush()
            except Exception as exc:  # the reader's error goes to the parent, whole
                msg = json.dumps({"type": type(exc).__name__, "message": str(exc)}).encode()
                out.write(_HEAD.pack(b"X", len(msg)) + msg)
                out.flush()
                return 1
            out.write(_HEAD.pack(b"E", 0))
            out.flush()
            if sys.stdin.buffer.read(1) != b"A":
                return 0
    except (BrokenPipeError, KeyboardInterrupt):
        # the parent went away: nothing more to say (and nothing to flush at exit)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def _error(kind: str, message: str) -> Exception:
    if kind == "CsvFormatError":
        return CsvFormatError(message)
    if kind == "McapFormatError":
        from ..capture.mcap import McapFormatError

        return McapFormatError(message)
    if kind in ("FileNotFoundError", "PermissionError", "IsADirectoryError"):
        return OSError(message)
    return MocapstreamError(message)


class ChildReader:
    """The parent's side: start the child, iterate a pass, ask for another, stop."""

    def __init__(self, kind: str, path: str | os.PathLike, batch: int) -> None:
        import mocapstream

        env = dict(os.environ)
        root = str(Path(mocapstream.__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH")
                                    else "")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "mocapstream.replay.reader_child", kind, str(path),
             str(batch)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
        )
        self.in_pass = True
        self.rows_read = 0
        self._head = bytearray(_HEAD.size)

    def _read_exact(self, n: int) -> bytearray | None:
        buf = bytearray(n)
        view = memoryview(buf)
        got = 0
        assert self.proc.stdout is not None
        while got < n:
            k = self.proc.stdout.readinto(view[got:])
            if not k:
                return None
            got += k
        return buf

    def _message(self) -> tuple[bytes, bytearray]:
        head = self._read_exact(_HEAD.size)
        if head is None:
            raise MocapstreamError("the capture reader process ended unexpectedly")
        kind, n = _HEAD.unpack(head)
        body = self._read_exact(n) if n else bytearray()
        if body is None:
            raise MocapstreamError("the capture reader process ended mid-message")
        return kind, body

    def pass_batches(self) -> Iterator[np.ndarray]:
        """The batches of the current pass, then it ends (``again`` starts the next)."""
        while self.in_pass:
            kind, body = self._message()
            if kind == b"B":
                frames = np.frombuffer(body, dtype=FRAME_DTYPE)
                self.rows_read += len(frames)
                yield frames
            elif kind == b"E":
                self.in_pass = False
            else:
                info = json.loads(body)
                self.in_pass = False
                raise _error(info.get("type", ""), info.get("message", "reader failed"))

    def again(self) -> None:
        while self.in_pass:  # the previous pass was left early: skip the rest of it
            for _ in self.pass_batches():
                pass
        assert self.proc.stdin is not None
        self.proc.stdin.write(b"A")
        self.proc.stdin.flush()
        self.in_pass = True

    def close(self) -> None:
        for f in (self.proc.stdin, self.proc.stdout):
            try:
                if f is not None:
                    f.close()
            except OSError:
                pass
        try:
            self.proc.wait(timeout=2)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


if __name__ == "__main__":
    raise SystemExit(_child(sys.argv[1], sys.argv[2], int(sys.argv[3])))

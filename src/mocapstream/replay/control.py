"""The replay server's answers to MocapApi's remote commands (docs/PROTOCOL.md, "Remote commands").

Each TCP client gets a ``ClientControl``: it cuts the command frames out of what the client sends
(``codecs.framer``), answers each with a Response then a Result (``TimeStamp`` always present),
and acts where a command means something for a replay: ``StopCapture`` pauses the stream to that
client and ``StartCapture`` resumes it; ``StartRecored`` / ``StopRecored`` record what is sent to
that client to ``<record_dir>/<TakeName>.mcap`` and send ``RecordStarted`` / ``RecordFinished``.
The other known commands are acknowledged and logged; an unknown one, or one we refuse, gets a
Result with code ``command.FAILURE`` and a message. Runs on the event loop; the recording is
written by its own thread, so the sending thread only queues packets.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

from ..codecs import command as cmd
from ..codecs.errors import DecodeError
from ..codecs.framer import Framer
from ..codecs.registry import FORMATS

log = logging.getLogger("mocapstream.replay")

#: The file a take is recorded to, in ``record_dir``.
TAKE_SUFFIX = ".mcap"
_STOP = object()


def _timestamp() -> float:
    return time.time()


def take_problem(name: Any) -> str | None:
    """Why ``name`` cannot name a take file (None: it can). A take is a plain file name in the
    record directory: no path separators, no ``..``, not empty."""
    if not isinstance(name, str) or not name.strip():
        return "TakeName must be a non-empty string"
    if "/" in name or "\\" in name or ".." in name or "\0" in name:
        return f"TakeName {name!r} must be a plain file name (no path separators, no '..')"
    return None


class TakeRecorder:
    """Writes the packets sent to one client to an MCAP capture, on its own thread."""

    def __init__(self, path: Path, format: str) -> None:
        from ..capture.open import create_capture

        self.path = path
        self.codec = FORMATS[format]
        self.sink = create_capture(path)  # refuses an existing file
        self.frames = 0
        self.undecodable = 0
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="mocapstream-take", daemon=True)
        self._thread.start()

    def put(self, packet: bytes) -> None:
        """Queue one packet as sent (any thread)."""
        self._q.put((packet, time.monotonic_ns(), time.time_ns()))

    def _run(self) -> None:
        from ..codecs.bvh_convert import pose_array_to_frames

        codec = self.codec
        try:
            while True:
                item = self._q.get()
                if item is _STOP:
                    return
                packet, mono, wall = item
                try:
                    recs = codec.decode(packet, allow_nonfinite=True)
                except DecodeError:  # a damaged packet (--faults): sent, but not a frame
                    self.undecodable += 1
                    continue
                if codec.poses:
                    recs = pose_array_to_frames(recs, skeleton=codec.skeleton())
                recs["recv_mono_ns"] = mono
                recs["recv_wall_ns"] = wall
                self.sink.write(recs)
                self.frames += len(recs)
        except BaseException as exc:  # a full disk: said in the RecordFinished, not a crash
            self._error = exc

    def close(self) -> str | None:
        """Finish the file; the error that stopped the writing, if any."""
        self._q.put(_STOP)
        self._thread.join()
        try:
            self.sink.close()
        except Exception as exc:
            self._error = self._error or exc
        return None if self._error is None else str(self._error)


class ClientControl:
    """Commands from one client: cut, answered, acted on, counted."""

    def __init__(self, client: Any, format: str, record_dir: Path | None) -> None:
        self.client = client
        self.format = format
        self.record_dir = record_dir
        # a client sends command frames only: cut them with a binary framer whatever the
        # stream's format (a text format's framer cuts at "||")
        self._framer = Framer(format if not FORMATS[format].text else
                              next(c.name for c in FORMATS.values() if not c.text))
        self.commands: Counter[str] = Counter()  # received, by name
        self.replies: Counter[str] = Counter()  # sent, by Type
        self.failures = 0  # Results with a failure code
        self.errors: Counter[str] = Counter()  # undecodable command frames, by kind
        self.recorder: TakeRecorder | None = None
        self.take: str | None = None
        self.takes: list[dict] = []

    def feed(self, data: bytes) -> list[bytes]:
        """What the client sent -> the reply frames to send back, in order."""
        self._framer.feed(data)
        out: list[bytes] = []
        for frame in self._framer.take_commands():
            try:
                msg = cmd.decode_message(frame)
            except DecodeError as exc:
                self.errors[exc.kind] += 1
                log.warning("replay: undecodable command frame from %s (%s)",
                            self.client.address, exc.kind)
                continue
            if not isinstance(msg, cmd.Command):
                self.errors["not-a-command"] += 1
                continue
            out += self._answer(msg)
        for kind, n in self._framer.errors.items():
            self.errors[kind] = n
        return out

    def _reply(self, msg: cmd.Message) -> bytes:
        self.replies[type(msg).__name__] += 1
        if isinstance(msg, cmd.Result) and not msg.ok:
            self.failures += 1
        return cmd.encode_message(msg)

    def _answer(self, c: cmd.Command) -> list[bytes]:
        self.commands[c.name] += 1
        out = [self._reply(cmd.Response(c.name, c.index))]
        notes: list[cmd.Notify] = []
        code, message = cmd.SUCCESS, "ok"
        if c.name not in cmd.COMMANDS:
            code, message = cmd.FAILURE, f"unknown command {c.name!r}"
        elif c.name == "StopCapture":
            self.client.set_paused(True)
            message = "stream paused"
        elif c.name == "StartCapture":
            self.client.set_paused(False)
            message = "stream resumed"
        elif c.name == "StartRecored":
            code, message, notes = self._start_take(c.fields.get("TakeName"))
        elif c.name == "StopRecored":
            code, message, notes = self._stop_take()
        log.info("replay: %s from %s (Index %d): code %d, %s", c.name, self.client.address,
                 c.index, code, message)
        out.append(self._reply(cmd.Result(c.name, c.index, code, message, _timestamp())))
        out += [self._reply(n) for n in notes]
        return out

    def _start_take(self, name: Any) -> tuple[int, str, list[cmd.Notify]]:
        if self.record_dir is None:
            return cmd.FAILURE, "recording is off: the replay was started without --record-dir", []
        if self.recorder is not None:
            return cmd.FAILURE, f"already recording take {self.take!r}", []
        problem = take_problem(name)
        if problem is not None:
            return cmd.FAILURE, problem, []
        path = self.record_dir / f"{name}{TAKE_SUFFIX}"
        try:
            rec = TakeRecorder(path, self.format)
        except (OSError, ValueError) as exc:
            return cmd.FAILURE, f"cannot record to {path}: {exc}", []
        self.client.set_recorder(rec)
        self.recorder, self.take = rec, name
        return cmd.SUCCESS, f"recording to {path}", [
            cmd.Notify("RecordStarted", {"TakeName": name, "Path": str(path)})]

    def _stop_take(self) -> tuple[int, str, list[cmd.Notify]]:
        if self.recorder is None:
            return cmd.FAILURE, "not recording", []
        rec, name = self.recorder, self.take
        body = self.finish_take()
        if body.get("Error"):
            return cmd.FAILURE, f"take {name!r} failed: {body['Error']}", [
                cmd.Notify("RecordFinished", body)]
        return cmd.SUCCESS, f"recorded {rec.frames} frames to {rec.path}", [
            cmd.Notify("RecordFinished", body)]

    def finish_take(self) -> dict:
        """Stop recording (StopRecored, or the client or server going away)."""
        rec, name = self.recorder, self.take
        if rec is None:
            return {}
        self.client.set_recorder(None)
        self.recorder = self.take = None
        error = rec.close()
        body = {"TakeName": name, "Path": str(rec.path), "Frames": rec.frames}
        if error:
            body["Error"] = error
        self.takes.append({"take": name, "path": str(rec.path), "frames": rec.frames,
                           "undecodable": rec.undecodable, "error": error})
        return body

    def as_dict(self) -> dict:
        return {"commands": dict(self.commands), "replies": dict(self.replies),
                "failures": self.failures, "errors": dict(self.errors), "takes": self.takes,
                "recording": self.take}


def totals(controls: list[ClientControl]) -> dict:
    """The summary's ``tcp.commands``: every command and reply, summed over the clients."""
    commands: Counter[str] = Counter()
    replies: Counter[str] = Counter()
    errors: Counter[str] = Counter()
    for c in controls:
        commands.update(c.commands)
        replies.update(c.replies)
        errors.update(c.errors)
    return {"received": sum(commands.values()), "by_command": dict(commands),
            "replies": dict(replies), "failures": sum(c.failures for c in controls),
            "errors": dict(errors), "takes": [t for c in controls for t in c.takes]}


__all__ = ["TAKE_SUFFIX", "ClientControl", "TakeRecorder", "take_problem", "totals"]
